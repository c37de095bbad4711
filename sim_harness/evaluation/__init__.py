"""The closed-loop evaluator: planners behind one interface, the receding-horizon loop, resumable run folders.

`python -m sim_harness eval|expert` run it (see `cli.py`); `python -m sim_harness report` reads its run folders.
"""
