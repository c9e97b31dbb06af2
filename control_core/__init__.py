"""SEA Lab's control core: pure numpy/Python math, no I/O and no processes.

Parameters (:mod:`.params`), the simulated plant and environments (:mod:`.plant`),
disturbances (:mod:`.disturbances`), sensors (:mod:`.sensors`), disturbance observers
(:mod:`.observers`), sliding-mode controllers (:mod:`.controllers`), references
(:mod:`.references`), metrics (:mod:`.metrics`) and the paper's scenarios
(:mod:`.scenario`).  See docs/derivations.md for the corrected equations.
"""

__version__ = "0.1.0"
