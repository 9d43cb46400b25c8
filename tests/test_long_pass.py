"""A long pass with a spin-up tracks in one piece (issue 14, item 4 and its "Long pass" target).

A seeded pass of ``ats3-longpass`` (the Day 269 eclipse attitude of Table 3-VI), shortened to N_SETS data sets
(6 min) and with its jerk raised to JERK, 22 times Table 3-VI's, so that the short pass strains a filter with a
constant spin acceleration as the four-hour pass does (the four-hour pass itself:
tests/benchmarks/bench_long_pass.py). References: the simulation's truth, and the batch over the very pulses
the filter used with the truth's cubic azimuth, both at the time of the filter's final state
(tests/long_pass.py).

- With the default process noise (the spin acceleration a random walk) the pass tracks in one segment, zero
  divergence alarms, and the final state is within 4 sigma of the truth. Without the walk (the engine before it
  existed: ``accel_deg_s2_per_sqrt_h = 0``) the windowed NIS declares divergence on this pass at t = 333 s
  (measured; not re-run here to keep the test short), so this test fails on that engine.
- With the cubic in the state (``sdddot_deg_s3`` free) and no process noise, the filter is the batch's model:
  its final state is within 0.2 combined sigma of the batch over the same pulses (measured: 0.004).
"""
import pytest

from spintrack.filters.scanner.state import ProcessNoise
from tests import long_pass as lp

N_SETS = 24                 # 368 s of data sets
JERK = 5e-8                 # deg/s^3: sddot 1.37e-4 -> 1.55e-4 deg/s^2 over the pass
SEED = 5
CUBIC = lp.FREE[:5] + ["sdddot_deg_s3"] + lp.FREE[5:]


@pytest.fixture(scope="module")
def spin_up():
    _, sim, tape = lp.simulate_pass("ats3-longpass", SEED, N_SETS, attitude={"sdddot_deg_s3": JERK}, moon=False)
    return tape, dict(sim.truth["parameters"])


def _one_segment(res):
    s = lp.summary(res)
    assert s["alarms"] == 0 and s["segments"] == 1, res.events
    assert s["updates"] > 0.4 * s["pulses"], s


def test_default_process_noise_tracks_the_spin_up_in_one_segment(spin_up):
    tape, truth = spin_up
    res, _ = lp.track(tape)
    _one_segment(res)
    c = lp.compare(res, None, truth)
    for k in lp.FREE:
        assert abs(c[k][1]) < 4.0, f"{k}: filter - truth = {c[k][1]:.2f} sigma"


def test_cubic_filter_ends_at_the_batch_over_the_same_pulses(spin_up):
    tape, truth = spin_up
    res, _ = lp.track(tape, ProcessNoise.none(), free=CUBIC)
    _one_segment(res)
    c = lp.compare(res, lp.batch_same_pulses(res, tape, truth, free=CUBIC), truth)
    for k in CUBIC:
        to_batch, to_truth = c[k]
        assert abs(to_batch) < 0.2, f"{k}: filter - batch = {to_batch:.3f} combined sigma"
        assert abs(to_truth) < 4.0, f"{k}: filter - truth = {to_truth:.2f} sigma"


def test_process_noise_from_the_options_then_the_configuration():
    import argparse
    import math

    from spintrack.filters.cli.common import UsageError
    from spintrack.filters.cli.track import process_noise
    from spintrack.filters.io.config import parse_config
    from spintrack.filters.scanner.state import Layout
    from spintrack.models.errors import InputError

    cfg = parse_config("[track]\naccel_noise_deg_s2_per_sqrt_h = 2e-5\nrate_noise_deg_s_per_sqrt_h = 0.5\n", "c.toml")
    args = argparse.Namespace(axis_noise=None, rate_noise=None, accel_noise=None)
    noise = process_noise(args, cfg)
    assert (noise.accel_deg_s2_per_sqrt_h, noise.rate_deg_s_per_sqrt_h) == (2e-5, 0.5)
    assert noise.axis_arcsec_per_sqrt_h == ProcessNoise().axis_arcsec_per_sqrt_h
    args.accel_noise = 3e-5
    assert process_noise(args, cfg).accel_deg_s2_per_sqrt_h == 3e-5        # the option wins
    # the variance per second on the state's diagonal: (deg/s^2)^2 per s = (value per sqrt(h))^2 / 3600
    q = process_noise(args, cfg).q_diag(Layout(lp.FREE))
    assert math.isclose(q[lp.FREE.index("sddot_deg_s2")], 3e-5 ** 2 / 3600.0, rel_tol=1e-15)
    assert math.isclose(q[lp.FREE.index("sdot_deg_s")], 0.5 ** 2 / 3600.0, rel_tol=1e-15)
    args.accel_noise = -1.0
    with pytest.raises(UsageError, match="--accel-noise"):
        process_noise(args, cfg)
    with pytest.raises(InputError, match=r"c\.toml:2: \[track\] accel_noise_deg_s2_per_sqrt_h = 1 is outside"):
        parse_config("[track]\naccel_noise_deg_s2_per_sqrt_h = 1\n", "c.toml")
