"""Small helpers shared by the entry points: clear one-line errors and boolean options."""

from __future__ import annotations

import argparse
import sys


def fail(error: BaseException) -> int:
    """Print `error` for a person (no traceback) and return the exit status 2."""
    print(f'error: {error}', file=sys.stderr)
    return 2


def parse_bool(text: str) -> bool:
    value = text.strip().lower()
    if value in ('1', 'true', 'yes', 'on'):
        return True
    if value in ('0', 'false', 'no', 'off'):
        return False
    raise argparse.ArgumentTypeError(f'expected true or false, got {text!r}')
