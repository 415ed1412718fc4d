"""OGBench datasets: loading and relabelling (ogbench_data), offline regeneration with OGBench's oracles (generate)."""
