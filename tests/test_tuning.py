"""Loop evaluation and FOPID tuning (eq. 38-42) against the reference figures and python-control."""

import math

import control
import numpy as np
import pytest

from deltasim.cli import build_parser
from deltasim.cli.tune import handle as run_tune
from deltasim.control import FOPIDGains, IOPIDGains, load_gains
from deltasim.control.fractional import OustaloupSpec, oustaloup_zpk
from deltasim.control.gains import load_gains_file
from deltasim.control.tuning import (
    FOPIDSpecs,
    controller_response,
    evaluate_gains,
    evaluate_sampled_loop,
    gains_for_crossover,
    reference_ise_s,
    tune_fopid,
)
from deltasim.errors import ConfigError

# The committed `tuned` preset is `deltasim tune --crossover-rad-s 190 --write deltasim/data/gains/tuned.json`:
# the paper's specs at the crossover Table 4's FOPID actually has (docs/control.md says why).
PRESET_SPECS = FOPIDSpecs(crossover_rad_s=190.0)


@pytest.fixture(scope="module")
def paper_result():
    return tune_fopid()


@pytest.fixture(scope="module")
def preset_result():
    return tune_fopid(PRESET_SPECS)


# deltasim/data/reference/README.md (the paper's gains against its specifications): Table 4's
# FOPID crosses at about 190 rad/s with about 75 deg, and has about 62 deg at 38.86 rad/s; the
# IOPID crosses at about 165 rad/s with about 76 deg.
@pytest.mark.parametrize(
    "controller, crossover, margin, margin_at_spec",
    [("fopid", 190.0, 75.0, 62.0), ("iopid", 165.0, 76.0, None)],
)
def test_table_4_against_reference_figures(controller, crossover, margin, margin_at_spec):
    # Tolerances: 2 % on the crossover, 1 deg on the margins (the README rounds).
    e = evaluate_gains(load_gains(controller, "paper"))
    assert e.crossover_rad_s == pytest.approx(crossover, rel=0.02)
    assert e.phase_margin_deg == pytest.approx(margin, abs=1.0)
    if margin_at_spec is not None:
        assert e.phase_at_spec_crossover_deg == pytest.approx(margin_at_spec, abs=1.0)


def test_iopid_margins_match_python_control():
    # Exact rational loop (kd s² + kp s + ki)/s³: crossover within 1e-6 relative, phase
    # margin within 1e-4 deg, gain margin within 1e-3 dB of control.stability_margins.
    g = load_gains("iopid", "paper")
    loop = control.tf([g.kd, g.kp, g.ki], [1.0, 0.0, 0.0, 0.0])
    gm, pm, _, wpc, wgc, _ = control.stability_margins(loop)
    e = evaluate_gains(g)
    assert e.crossover_rad_s == pytest.approx(wgc, rel=1e-6)
    assert e.phase_margin_deg == pytest.approx(pm, abs=1e-4)
    assert e.phase_crossover_rad_s == pytest.approx(wpc, rel=1e-6)
    assert e.gain_margin_db == pytest.approx(20 * math.log10(gm), abs=1e-3)


@pytest.mark.parametrize("source", ["paper"])
def test_fopid_margins_match_python_control_on_oustaloup_loop(source):
    # High-order rational approximation (Oustaloup, 19 pairs per operator over [1e-4, 1e5]
    # rad/s) of C(s)/s², margins by python-control: crossover within 0.5 %, phase margin within
    # 0.5 deg of the exact fractional evaluation.
    g = load_gains("fopid", source)
    spec = OustaloupSpec()

    def frac(alpha):
        n = int(round(-alpha)) if alpha < 0 else 0
        z, p, k = oustaloup_zpk(alpha + n, spec)
        sys = control.ss(control.zpk(z, p, k))
        for _ in range(n):
            sys = sys * control.ss(control.tf([1.0], [1.0, 0.0]))
        return sys

    c = control.ss([], [], [], [[g.kp]]) + g.ki * frac(-g.lam) + g.kd * frac(g.mu)
    omega = np.logspace(-1, 4, 2000)
    mag, phase, _ = control.frequency_response(c * control.tf([1.0], [1.0, 0.0, 0.0]), omega)
    frd = control.frd(mag * np.exp(1j * phase), omega)
    _, pm, _, _, wgc, _ = control.stability_margins(frd)
    e = evaluate_gains(g)
    assert e.crossover_rad_s == pytest.approx(wgc, rel=5e-3)
    assert e.phase_margin_deg == pytest.approx(pm, abs=0.5)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_controller_phase_is_bounded_by_90_mu(seed):
    # The feasibility argument: ∠C(jω) < 90 μ deg for any positive gains with λ + μ ≤ 2
    # (checked on 2000 frequencies for 50 random gain sets per seed, no tolerance).
    rng = np.random.default_rng(seed)
    omega = np.logspace(-3, 5, 2000)
    for _ in range(50):
        lam = rng.uniform(0.1, 1.9)
        g = FOPIDGains(*(10 ** rng.uniform(-1, 5, size=3)), lam, rng.uniform(0.05, 2.0 - lam))
        assert np.degrees(np.angle(controller_response(g, omega))).max() < 90.0 * g.mu


def test_paper_specs_are_reported_infeasible(paper_result):
    r = paper_result
    assert not r.feasible
    by_eq = {c.equation: c for c in r.checks}
    assert not by_eq["(38)"].met and not by_eq["(40)"].met
    assert all(by_eq[eq].met for eq in ("(39)", "(41)", "(42)", "ISE"))
    assert any("mu > 1.111" in reason for reason in r.reasons)
    assert any("phase slope (40)" in reason for reason in r.reasons)
    # No flat-phase design with gains above the floor regulates (the reason (40) is a penalty).
    assert r.flat_phase_candidates > 100 and r.flat_phase_regulating_count == 0
    # The phase margin stays below the 90 mu_max bound, and reaches the best value found by a
    # dense search (82.38 deg with 12+ starts; tolerance 0.5 deg); crossover within 0.1 %.
    assert 81.9 < r.evaluation.phase_margin_deg < 90.0
    assert r.evaluation.crossover_rad_s == pytest.approx(38.86, rel=1e-3)


@pytest.mark.parametrize("fixture", ["paper_result", "preset_result"])
def test_tuned_gains_regulate_the_sampled_loop(fixture, request):
    # The tuner's hard requirements, re-checked independently: stable sampled loop (every
    # discrete eigenvalue inside the unit circle), error below 5 % of its initial value after
    # 5 s, ISE within 0.1 % of the target, and a real proportional term (k_p at least 10 % of
    # w_c^2: the old tuner's pure derivative had k_p = 1e-5 w_c^2).
    r = request.getfixturevalue(fixture)
    w_c = r.specs.crossover_rad_s
    sampled = evaluate_sampled_loop(r.gains)
    assert sampled.spectral_radius < 1.0
    assert sampled.decay_ratio < 0.05
    assert sampled.ise_s <= r.specs.ise_limit_s * 1.001
    assert r.gains.kp > 0.1 * w_c**2
    # ISE target: 1.5x the critically damped PD with the same crossover.
    assert r.specs.ise_limit_s == pytest.approx(1.5 * 1.25 * math.sqrt(2 + math.sqrt(5)) / w_c, rel=1e-12)


def test_reference_ise_matches_simulated_pd():
    # The ISE yardstick against a direct simulation of s^2 + 2 w s + w^2 from e(0) = 1
    # (fine Euler steps; 0.5 % tolerance for the integration error).
    w, dt = 20.0, 1e-5
    crossover = w * math.sqrt(2 + math.sqrt(5))
    e, v, ise = 1.0, 0.0, 0.0
    for _ in range(int(2.0 / dt)):
        ise += e * e * dt
        v += (-2 * w * v - w * w * e) * dt
        e += v * dt
    assert reference_ise_s(crossover) == pytest.approx(ise, rel=5e-3)


@pytest.mark.parametrize(
    "w_c, lam, mu, pm, slope", [(38.86, 0.5, 0.999, 82.4, 0.21), (190.0, 0.5, 0.9998, 82.4, 0.042), (38.86, 1.0, 1.0, 70.0, 0.5)]
)
def test_gains_for_crossover_places_the_loop_shape(w_c, lam, mu, pm, slope):
    # The closed-form gains give |L(jw_c)| = 1 within 1e-9, the phase within 1e-9 deg and the
    # phase slope within 1e-9 deg/(rad/s) (checked with the independent evaluation).
    k = gains_for_crossover(lam, mu, pm, slope, w_c)
    assert np.all(k > 0)
    g = FOPIDGains(*map(float, k), lam, mu)
    w = np.array([w_c])
    from deltasim.control.loopshape import loop_response, phase_slope_deg_per_rad_s

    assert abs(loop_response(g, w)[0]) == pytest.approx(1.0, abs=1e-9)
    assert math.degrees(np.angle(-loop_response(g, w)[0])) == pytest.approx(pm, abs=1e-9)
    assert phase_slope_deg_per_rad_s(g, w)[0] == pytest.approx(slope, abs=1e-9)


def test_committed_tuned_gains_are_the_tuner_output(preset_result):
    # deltasim/data/gains/tuned.json was written by `deltasim tune --crossover-rad-s 190 --write`. The
    # tuner is deterministic on one machine (grid starts, SLSQP), but its optimum is flat along k_i
    # (and μ just below 1): on other CPUs' BLAS kernels SLSQP stops elsewhere on that ridge
    # (measured on two AMD EPYCs: k_i 0.6 % and 3.4 % apart, μ 2e-4, the phase margin within
    # 0.0005 deg, the ISE within 8e-6). So the committed loop must be the tuner's within 0.01 deg of
    # phase margin, 0.01 % of crossover and 0.01 % of ISE, k_p and k_d within 1 %, λ and μ within
    # 1e-3, and k_i, the ridge's direction, within 5 %.
    from deltasim.control.tuning import evaluate_gains, evaluate_sampled_loop

    tuned = load_gains("fopid", "tuned")
    found_gains = preset_result.gains
    assert tuned.kp == pytest.approx(found_gains.kp, rel=1e-2) and tuned.kd == pytest.approx(found_gains.kd, rel=1e-2)
    assert tuned.lam == pytest.approx(found_gains.lam, abs=1e-3) and tuned.mu == pytest.approx(found_gains.mu, abs=1e-3)
    assert tuned.ki == pytest.approx(found_gains.ki, rel=5e-2)
    committed, found = evaluate_gains(tuned), evaluate_gains(preset_result.gains)
    assert committed.phase_margin_deg == pytest.approx(found.phase_margin_deg, abs=1e-2)
    assert committed.crossover_rad_s == pytest.approx(found.crossover_rad_s, rel=1e-4)
    assert evaluate_sampled_loop(tuned).ise_s == pytest.approx(evaluate_sampled_loop(preset_result.gains).ise_s, rel=1e-4)
    assert load_gains("iopid", "tuned") == IOPIDGains.from_pole_placement(1.0, 80.0, 0.5)


def test_tuner_is_reproducible(paper_result):
    # Running again gives identical gains (deterministic: no random starts).
    again = tune_fopid()
    for name in ("kp", "ki", "kd", "lam", "mu"):
        assert getattr(again.gains, name) == pytest.approx(getattr(paper_result.gains, name), rel=1e-9)


def test_table_4_mu_caps_the_phase_margin():
    # With mu <= 0.88 (Table 4's), no gains reach more than 79.2 deg.
    r = tune_fopid(mu_max=0.88, n_starts=3)
    assert r.evaluation.phase_margin_deg < 79.2
    assert not r.feasible


def test_feasible_specs_are_met():
    # A reachable request (60 deg, flatness not asked) is met within the specs' tolerances,
    # together with every sampled-loop requirement.
    r = tune_fopid(FOPIDSpecs(phase_margin_deg=60.0, flat_phase=False), n_starts=3)
    assert r.feasible, r.reasons
    assert r.evaluation.phase_margin_deg == pytest.approx(60.0, abs=1.0)


def _args(*argv):
    return build_parser().parse_args(["tune", *argv])


def test_cli_evaluate_prints_table(capsys):
    assert run_tune(_args("--evaluate", "paper")) == 0
    out = capsys.readouterr().out
    assert "phase margin" in out and "met?" in out and "FOPID kp=2861" in out and "IOPID kp=6480" in out


def test_cli_write_and_bad_source(tmp_path, capsys):
    path = tmp_path / "g.json"
    assert run_tune(_args("--phase-margin-deg", "60", "--starts", "4", "--write", str(path))) == 0
    assert set(load_gains_file(path)) == {"fopid", "iopid"}
    with pytest.raises(ConfigError, match="paper, tuned"):
        run_tune(_args("--evaluate", str(tmp_path / "missing.json")))
    with pytest.raises(ConfigError, match="omega_s < omega_c < omega_t"):
        run_tune(_args("--omega-t-rad-s", "10"))


def test_widening_mu_max_never_gives_a_worse_margin(paper_result):
    # the mu <= 1.5 search holds the mu <= 1 grid, so its optimum can only be as good or better
    # (tolerance 0.05 deg for SLSQP's convergence)
    wider = tune_fopid(FOPIDSpecs(), mu_max=1.5)
    assert wider.evaluation.phase_margin_deg >= paper_result.evaluation.phase_margin_deg - 0.05


def test_seed_moves_the_starts_reproducibly(tmp_path):
    # --seed offsets every SLSQP start (up to half a grid step): the optimum moves a little, and
    # the same seed gives the same gains; without it the grid points themselves are the starts
    specs = FOPIDSpecs(phase_margin_deg=60.0, flat_phase=False)
    grid = tune_fopid(specs, n_starts=2)
    assert tune_fopid(specs, n_starts=2, seed=None).gains == grid.gains
    one = tune_fopid(specs, n_starts=2, seed=1)
    assert tune_fopid(specs, n_starts=2, seed=1).gains == one.gains
    assert one.gains != grid.gains
    assert one.feasible, one.reasons  # the offsets keep the starts feasible


def test_cli_seed_changes_the_written_gains(tmp_path):
    written = {}
    for seed in (None, 1):
        path = tmp_path / f"g{seed}.json"
        argv = ["--phase-margin-deg", "60", "--starts", "2", "--write", str(path)] + (["--seed", str(seed)] if seed is not None else [])
        assert run_tune(_args(*argv)) == 0
        written[seed] = load_gains_file(path)["fopid"]
    assert written[1] != written[None]
    assert "seed=1" in (tmp_path / "g1.json").read_text()
