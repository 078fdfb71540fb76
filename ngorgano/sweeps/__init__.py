"""Parameter sweeps on Dask: a sweep file, its members' runs, one results table.

:func:`sweep` runs a sweep file (:mod:`.spec`) on a local Dask cluster or an existing
scheduler (:mod:`.runner`); :mod:`.metrics` reduces each member's final state; :mod:`.plot`
draws one metric over the varied keys. Needs ``pip install "ngorgano[sweep]"``.
"""

from .runner import Progress, run_member, sweep
from .spec import Sweep, load_sweep

__all__ = ["Progress", "Sweep", "load_sweep", "run_member", "sweep"]
