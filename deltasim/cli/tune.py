"""``deltasim tune``: tune the FOPID on 1/s² to the paper's frequency specs, or evaluate gains."""

from __future__ import annotations

import argparse
import time

from deltasim.cli.common import ExitCode, positive_int, seed_type
from deltasim.control.specs import DEFAULT_MU_MAX, DEFAULT_STARTS, FOPIDSpecs
from deltasim.names import GainsPreset


def add_parser(sub) -> None:
    """Register ``deltasim tune`` on the CLI's subparsers."""
    p = sub.add_parser("tune", help="tune the FOPID on 1/s^2 to the paper's frequency specs, or evaluate gains")
    d = FOPIDSpecs()
    p.add_argument("--evaluate", metavar="SOURCE",
                   help=f"evaluate gains instead of tuning: {GainsPreset.listing(' | ')} | path to a gains JSON file")
    p.add_argument("--write", metavar="FILE",
                   help="write the tuned FOPID (and the eq. 33 IOPID) to this gains JSON file")
    p.add_argument("--phase-margin-deg", type=float, default=d.phase_margin_deg, help="phase margin pm of eq. (38) (default %(default)g deg)")
    p.add_argument("--crossover-rad-s", type=float, default=d.crossover_rad_s, help="crossover frequency w_c of eq. (39) (default %(default)g rad/s)")
    p.add_argument("--mt-db", type=float, default=d.complementary_max_db, help="largest |T| M_t of eq. (41) in the noise band (default %(default)g dB)")
    p.add_argument("--ms-db", type=float, default=d.sensitivity_max_db, help="largest |S| M_s of eq. (42) in the disturbance band (default %(default)g dB)")
    p.add_argument("--omega-t-rad-s", type=float, default=None, help="noise band start (default 10 w_c, rad/s)")
    p.add_argument("--omega-s-rad-s", type=float, default=None, help="disturbance band end (default w_c/10, rad/s)")
    p.add_argument("--ise-max-s", type=float, default=None,
                   help="ISE target of the sampled loop after a unit initial error, in s "
                        "(default 1.5 x that of the zeta=1 PD with the same crossover)")
    p.add_argument("--mu-max", type=float, default=DEFAULT_MU_MAX,
                   help="upper bound on mu (default %(default)g; pm = 100 deg needs mu > 1.11)")
    p.add_argument("--starts", type=positive_int, default=DEFAULT_STARTS,
                   help="number of SLSQP starts (best grid points of distinct (lam, mu) cells; default %(default)s)")
    p.add_argument("--seed", type=seed_type, default=None,
                   help="move each SLSQP start by a random offset of up to half a grid step, drawn from this seed, "
                        "to see how much the optimum depends on the starts (default: no offset; the tuner is "
                        "then deterministic, as it is for any one seed)")
    p.add_argument("--strict", action="store_true", help="fail (non-zero exit) if any spec is not met")
    p.set_defaults(handler=handle)


def _specs_from_args(args: argparse.Namespace) -> FOPIDSpecs:
    return FOPIDSpecs(
        phase_margin_deg=args.phase_margin_deg,
        crossover_rad_s=args.crossover_rad_s,
        complementary_max_db=args.mt_db,
        sensitivity_max_db=args.ms_db,
        noise_from_rad_s=args.omega_t_rad_s,
        disturbance_below_rad_s=args.omega_s_rad_s,
        ise_max_s=args.ise_max_s,
    )


def handle(args: argparse.Namespace) -> ExitCode:
    """Tune (default) or ``--evaluate`` gains; print the spec table.

    With ``--strict``, a spec not met raises `TuningError` (exit 2).
    """
    from deltasim.control.gains import load_gain_sets
    from deltasim.control.loopshape import check_specs, describe_gains, evaluate_gains, format_checks, format_evaluation
    from deltasim.control.sampled import evaluate_sampled_loop
    from deltasim.control.tuning import tune_fopid, write_tuned_gains
    from deltasim.errors import TuningError

    specs = _specs_from_args(args)
    if args.write:
        from deltasim.outputs import check_destination

        check_destination(args.write, what="the gains file")  # before tuning: never a run's file, a link, the installed package
    if args.evaluate:
        all_met = True
        for gains in load_gain_sets(args.evaluate).values():
            evaluation = evaluate_gains(gains, specs)
            checks = check_specs(evaluation, specs, evaluate_sampled_loop(gains))
            all_met &= all(c.met for c in checks)
            print(format_checks(f"{args.evaluate}: {describe_gains(gains)}", checks))
            print(format_evaluation(evaluation))
            print()
        if args.strict and not all_met:
            raise TuningError(f"gains '{args.evaluate}' do not meet every spec")
        return ExitCode.OK
    started = time.perf_counter()
    result = tune_fopid(specs, mu_max=args.mu_max, n_starts=args.starts, seed=args.seed)
    print(format_checks(f"tuned (mu <= {args.mu_max:g}): {describe_gains(result.gains)}", result.checks))
    print(format_evaluation(result.evaluation))
    for reason in result.reasons:
        print(f"  not met: {reason}")
    print(f"  tuned in {time.perf_counter() - started:.1f} s")
    if args.write:
        print(f"wrote {write_tuned_gains(args.write, result, n_starts=args.starts, seed=args.seed)}")
    if args.strict and not result.feasible:
        raise TuningError("specs not met: " + "; ".join(result.reasons))
    return ExitCode.OK
