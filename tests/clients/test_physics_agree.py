"""The simulator keeps its own (numpy-only) copy of the path-loss physics; it must agree with
the scenario families' (service/core/data/radio.py): the same log-distance law and the same
thermal noise floor."""

import math

import numpy as np
import pytest
import torch

from clients.mec_cell import CellConfig, path_gain
from service.core.data.radio import log_distance_loss_db, thermal_noise_w


@pytest.mark.parametrize("exponent", [2.0, 2.8, 4.0])
def test_the_simulators_path_gain_is_the_families_log_distance_law(exponent):
    carrier_ghz = 2.0
    distances = np.array([1.0, 10.0, 150.0, 900.0])
    loss_at_1m = float(log_distance_loss_db(torch.tensor([1.0], dtype=torch.float64), carrier_ghz, exponent)[0])
    config = CellConfig(ref_gain_db=-loss_at_1m, ref_distance_m=1.0, path_loss_exponent=exponent, shadowing_db=0.0)
    simulator = path_gain(distances, config, np.random.default_rng(0))
    families = 10 ** (-log_distance_loss_db(torch.tensor(distances), carrier_ghz, exponent).numpy() / 10)
    assert simulator == pytest.approx(families, rel=1e-12)


def test_the_simulators_noise_floor_is_thermal_noise_over_its_band():
    config = CellConfig()
    # -174 dBm/Hz over the band plus the noise figure the default -104 dBm implies (10 dB at 1 MHz).
    noise_figure_db = config.noise_dbm + 174.0 - 10 * math.log10(config.bandwidth_hz)
    assert config.noise_w == pytest.approx(thermal_noise_w(config.bandwidth_hz, noise_figure_db), rel=1e-12)
