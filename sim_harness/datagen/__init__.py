"""Reference-trace datasets (seed §3.2, appendix A.2 steps 3-4): annotated skeletons of expert demonstrations,
modality variants, trace expansion and the dataset folder. ``python -m sim_harness datagen --help``."""
