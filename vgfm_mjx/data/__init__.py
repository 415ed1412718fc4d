"""OGBench datasets: loading and relabelling (ogbench_data), offline regeneration with OGBench's oracles (generate)."""

from vgfm_mjx.data.generate import generate_if_missing

__all__ = ('generate_if_missing',)
