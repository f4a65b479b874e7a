"""The one training configuration: every knob of a pretraining or fine-tuning run."""

from __future__ import annotations

from dataclasses import dataclass, field, fields

from service.core.data import PaperDistribution
from service.core.postprocess import DEFAULT_PIPELINE

# Paper: 2048 training samples per epoch.
SAMPLES_PER_EPOCH = 2048


@dataclass
class TrainConfig:
    """Every knob of one training run; ``lognn train --config FILE`` reads these names."""

    steps: int = 200
    learning_rate: float = 1e-4
    batch_size: int = 32
    seed: int = 0
    eval_every: int = 50
    final_lr_fraction: float = 0.1
    grad_clip: float = 1.0
    cpu_head_weight: float = 0.2
    rate_floor: float = 1e-9
    sqrt_eps: float = 1e-12
    eval_pipeline: str = DEFAULT_PIPELINE
    threads: int = 1
    min_servers: int = 2
    max_servers: int = 35
    min_ratio: float = 2.0
    max_ratio: float = 4.0
    real_units_fraction: float = 0.1
    sparse_fraction: float = 0.1
    held_out: int = 48
    equal_links: bool = True
    model: dict = field(default_factory=dict)

    def distribution(self) -> PaperDistribution:
        return PaperDistribution(
            self.min_servers,
            self.max_servers,
            self.min_ratio,
            self.max_ratio,
            group_size=self.batch_size,
            real_units_fraction=self.real_units_fraction,
            sparse_fraction=self.sparse_fraction,
            equal_links=self.equal_links,
        )

    @classmethod
    def from_dict(cls, values: dict) -> TrainConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown training config fields: {', '.join(unknown)}")
        return cls(**values)
