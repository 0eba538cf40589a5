"""The run directory and the recipes that fill it.

* ``run_dir``: the run directory every command shares, its layout, manifest and dataset lookup.
* ``recipes``: one TOML file per experiment, checked against the commands' own configs.
* ``graph``: the order of a recipe's tasks (each after what it reads, the longest chains first).
* ``executors``: where the tasks run (in process, a local process pool, or Ray).
"""
