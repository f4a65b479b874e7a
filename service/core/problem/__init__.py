"""The MEC delay problem of docs/MODEL.md, as pure functions over padded dense tensors.

Everything that decides how good an allocation is lives in this package and nowhere
else: the data types (:mod:`.types`), the exact objective (:mod:`.objective`), its training
relaxation (:mod:`.relaxation`), the feasibility check and repair (:mod:`.feasibility`), the
power fill and per-server power control (:mod:`.power`), single-user moves (:mod:`.moves`)
and the unit normalisation (:mod:`.units`). Training, the solvers, the benchmarks and the
HTTP API all call these functions, so a predicted delay is the delay.
"""

from .feasibility import checked_report, feasibility_violations, make_feasible
from .moves import single_move_deltas
from .objective import (
    LN2,
    DelayReport,
    batch_mean_delay,
    computing_lower_bound,
    evaluate,
    kkt_cpu_split,
    link_delays,
    server_computing_delay,
    transmission_rates,
    user_delays,
)
from .power import fill_server_power, server_power_control
from .relaxation import relaxed_user_delays
from .types import (
    Allocation,
    Batch,
    Params,
    Scenario,
    UserDelays,
    best_link,
    collate,
    one_hot_association,
    per_scenario,
)
from .units import CANONICAL_NOISE, Scale, denormalise, normalise

__all__ = [
    "CANONICAL_NOISE",
    "LN2",
    "Allocation",
    "Batch",
    "DelayReport",
    "Params",
    "Scale",
    "Scenario",
    "UserDelays",
    "batch_mean_delay",
    "best_link",
    "checked_report",
    "collate",
    "computing_lower_bound",
    "denormalise",
    "evaluate",
    "feasibility_violations",
    "fill_server_power",
    "kkt_cpu_split",
    "link_delays",
    "make_feasible",
    "normalise",
    "one_hot_association",
    "per_scenario",
    "relaxed_user_delays",
    "server_computing_delay",
    "server_power_control",
    "single_move_deltas",
    "transmission_rates",
    "user_delays",
]
