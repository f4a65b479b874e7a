"""Scenarios for training, benchmarks and tests: the scenario families and the paper's draw.

Every generator is seeded (a ``torch.Generator`` in, a :class:`Scenario` out). The families'
physics is written down in docs/MODEL.md ("Scenario families").
"""

from .describe import describe, interference_to_noise_db
from .families import (
    DEFAULT_WEIGHTS,
    FAMILIES,
    REFERENCE_COUNT,
    REFERENCE_SEED,
    ComputeRanges,
    Family,
    GeometricCell,
    HotspotLayout,
    Mixture,
    NeighbourLinks,
    PaperCell,
    Sizes,
    SpatialCell,
    UniformLayout,
    reference_set,
)
from .paper import paper_instances, paper_scenario, to_real_units
from .radio import Radio, RadioRanges

__all__ = [
    "DEFAULT_WEIGHTS",
    "FAMILIES",
    "REFERENCE_COUNT",
    "REFERENCE_SEED",
    "ComputeRanges",
    "Family",
    "GeometricCell",
    "HotspotLayout",
    "Mixture",
    "NeighbourLinks",
    "PaperCell",
    "Radio",
    "RadioRanges",
    "Sizes",
    "SpatialCell",
    "UniformLayout",
    "describe",
    "interference_to_noise_db",
    "paper_instances",
    "paper_scenario",
    "reference_set",
    "to_real_units",
]
