"""JSONL logs of a run (one row per member and step) that survive interruption and resumption."""

from __future__ import annotations

import json
import os

TRAIN_LOG = 'train_metrics.jsonl'
EVAL_LOG = 'eval.jsonl'


def read_rows(path: str) -> list[dict]:
    if not os.path.exists(path):
        return []
    rows = []
    with open(path) as f:
        for line in f:
            line = line.strip()
            if line:
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError:  # a line cut by an interruption
                    break
    return rows


def append_rows(path: str, rows: list[dict]) -> None:
    with open(path, 'a') as f:
        for row in rows:
            f.write(json.dumps(row) + '\n')
        f.flush()


def truncate_after(path: str, step: int) -> None:
    """Drop rows logged after `step` (work after the checkpoint a run resumes from), atomically."""
    if not os.path.exists(path):
        return
    kept = [r for r in read_rows(path) if r['step'] <= step]
    tmp = path + '.tmp'
    with open(tmp, 'w') as f:
        for row in kept:
            f.write(json.dumps(row) + '\n')
    os.replace(tmp, path)
