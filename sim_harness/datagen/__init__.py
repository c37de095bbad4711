"""Reference-trace datasets (seed §3.2, appendix A.2 steps 3-4): annotated skeletons of expert demonstrations,
modality variants, trace expansion and the dataset folder. ``python -m sim_harness datagen --help``.

Importing the package registers the ``datagen`` command group on the harness CLI (``sim_harness.cli`` imports this
package before it runs)."""

from sim_harness.cli import app as _harness_app

from .cli import app as _datagen_app

_harness_app.add_typer(_datagen_app, name="datagen")
