"""The MEC delay problem of docs/MODEL.md on edge lists, as pure functions.

Everything that decides how good an allocation is lives in this package and nowhere else:
the data types (:mod:`.types`), segment reductions (:mod:`.segment`), the rate and delay of a
link (:mod:`.physics`), the exact objective and its training relaxation (:mod:`.objective`),
the feasibility check and repair (:mod:`.feasibility`), the power fill and per-server power
control (:mod:`.power`), single-user moves (:mod:`.moves`, run by :mod:`.compiled_moves`) and
the unit normalisation (:mod:`.units`). The serving path's steps run as compiled kernels with
the same bits as the tensor code they stand in for: :mod:`.compiled_units` (normalisation),
:mod:`.compiled_post` (the default pipeline around its moves and power control, the floor),
:mod:`.compiled_check` (the exact check of a passing answer). Training, the
solvers, the benchmarks and the HTTP API all call these functions, so a predicted delay is
the delay. Every cost is linear in links (times a server's load where exactness needs it).
"""

from .feasibility import (
    allocation_from_choice,
    checked_report,
    fallback_choice,
    feasibility_violations,
    make_feasible,
)
from .moves import best_snr_choice, improve
from .objective import (
    DelayReport,
    UserDelays,
    computing_lower_bound,
    evaluate,
    kkt_cpu_split,
    link_delays,
    local_delays,
    relaxed_user_delays,
    server_computing_delay,
    transmission_rates,
    user_delays,
)
from .physics import LN2
from .power import fill_server_power, grouped_power, one_hot, server_power_control
from .types import LOCAL, Allocation, Batch, Params, Scenario, collate
from .units import NumericalRangeError, Scale, delay_range_error, denormalise, normalise

__all__ = [
    "LN2",
    "LOCAL",
    "Allocation",
    "Batch",
    "DelayReport",
    "NumericalRangeError",
    "Params",
    "Scale",
    "Scenario",
    "UserDelays",
    "allocation_from_choice",
    "best_snr_choice",
    "checked_report",
    "collate",
    "computing_lower_bound",
    "delay_range_error",
    "denormalise",
    "evaluate",
    "fallback_choice",
    "feasibility_violations",
    "fill_server_power",
    "grouped_power",
    "improve",
    "kkt_cpu_split",
    "link_delays",
    "local_delays",
    "make_feasible",
    "normalise",
    "one_hot",
    "relaxed_user_delays",
    "server_computing_delay",
    "server_power_control",
    "transmission_rates",
    "user_delays",
]
