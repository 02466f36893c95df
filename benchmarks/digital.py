"""The digital loop side by side: the project's fixed-grid fast path against the same loop in Numba and CasADi.

python -m benchmarks.digital [--n 1024] [--t1 10] [--rate 1000] [--noise-q 1e-3] [--noise-qd 0.1]
                             [--methods project,numba,casadi,casadi_jit] [--casadi-subset N] [--threads K]

The loop is the one of docs/digital.md that the tuner trains on and the deployment targets use (SFFTAC,
the paper's gains, no delay, the measured velocity, forward Euler adaptive states, the plant by classical
RK4 on substeps of at most 0.5 ms between samples, disturbance and saturation on), from the same states
(the default distribution) with the same sensor noise: row i's standard normal draws are the project's
(`sfftac_jax.digital.sensor_noise` of fold_in(PRNGKey(noise seed), i)), drawn once and handed to the
peers, so that every method computes the same rollouts. The peers' draws are made before their clocks
start; the project draws its own inside the timed call (a threefry per rollout), as `montecarlo` does.

Methods: `project`, `sfftac_jax.montecarlo.run_rollouts` with `digital=` (each device's rows vmapped in
one `lax.scan` over the grid), the whole batch in one call; `numba`, benchmarks/model_numba.py's
`digital_batch` (scalar code, `prange` over the rows); `casadi`, benchmarks/model_casadi.py's one-sample
SX function, `mapaccum` over the samples and `map` over the rows on `--threads` threads (CasADi's
virtual machine); `casadi_jit`, the same with the sample function compiled to C by CasADi's `jit`
(gcc -O3 -march=native, needs a C compiler). A subset is extrapolated per rollout. Every method's q on the 0.01 s grid,
ISE and torque variation are compared with the project's, row by row: over seconds the sampled loop
amplifies round-off in its boundary layer (docs/digital.md), so identical programs in different
arithmetic orders drift apart by up to ~1e-3 rad; the short-horizon agreement is what the smoke test
(tests/test_benchmarks_smoke.py) holds to 1e-9.
"""

import argparse
import math
import sys
import time

from sfftac_jax.devices import use_all_cpu_cores

use_all_cpu_cores()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from sfftac_jax.cli import nonnegative_float, positive_int, seed_int  # noqa: E402
from sfftac_jax.closed_loop import paper_closed_loop  # noqa: E402
from sfftac_jax.digital import DigitalLoop, row_key, sensor_noise  # noqa: E402
from sfftac_jax.initial_states import sample_initial_states  # noqa: E402
from sfftac_jax.metrics import ise  # noqa: E402
from sfftac_jax.montecarlo import run_rollouts  # noqa: E402
from sfftac_jax.reference import PaperReference  # noqa: E402
from sfftac_jax.simulate import SAVE_DT, save_grid  # noqa: E402

from .common import add_common_args, check_out, choice_list, horizon, save, script, script_parser, table, timed  # noqa: E402
from .model_numpy import loop_parameters  # noqa: E402

METHODS = ("project", "numba", "casadi", "casadi_jit")


def build_parser() -> argparse.ArgumentParser:
    p = script_parser("digital", __doc__)
    p.add_argument("--n", type=positive_int, default=1024, help="initial states (default 1024)")
    p.add_argument("--t1", type=horizon, default=10.0, help="horizon [s] (default 10)")
    p.add_argument("--rate", type=positive_int, default=1000, help="sample rate [Hz] (default 1000)")
    p.add_argument("--noise-q", type=nonnegative_float, default=1e-3, help="std of the q noise [rad] (default 1e-3)")
    p.add_argument("--noise-qd", type=nonnegative_float, default=0.1, help="std of the qd noise [rad/s] (default 0.1)")
    p.add_argument("--noise-seed", type=seed_int, default=0, help="seed of the sensor noise (default 0)")
    p.add_argument("--methods", type=choice_list(METHODS, "method"), default=list(METHODS),
                   help=f"comma-separated, any of {','.join(METHODS)} (default all; the project always runs: it "
                        "is every comparison's reference)")
    p.add_argument("--casadi-subset", type=positive_int, default=None,
                   help="rows run through CasADi's virtual machine (default all n); its time is extrapolated")
    p.add_argument("--threads", type=positive_int, default=None,
                   help="threads of Numba and of CasADi's map (default: one per core)")
    add_common_args(p, "digital")
    return p


def _row(method, setting, states_run, n, times, compile_s=None) -> dict:
    best = min(times)
    return {"method": method, "setting": setting, "states_run": states_run, "run_s": times, "best_s": best,
            "compile_s": compile_s, "rollouts_per_s": states_run / best, "extrapolated_s": best * n / states_run}


def _agreement(qs, tv, t1, project) -> dict:
    """Row-by-row differences of a method's q grid (B, N, 2) and torque variation sums (B,) to the project's."""
    b = qs.shape[0]
    t = save_grid(t1, SAVE_DT)
    q_ref = np.asarray(jax.vmap(lambda s: PaperReference()(s)[0])(t))
    ise_m = np.asarray(jax.vmap(lambda q: ise(t, q - q_ref))(qs))
    rel = lambda a, r: np.abs(a / r - 1.0)  # noqa: E731
    return {
        "max_abs_q_final_diff_rad": float(np.abs(qs[:, -1] - project["q_final"][:b]).max()),
        "max_rel_ise_diff": float(rel(ise_m, project["ise"][:b]).max()),
        "median_rel_ise_diff": float(np.median(rel(ise_m, project["ise"][:b]))),
        "max_rel_torque_variation_diff": float(rel(tv / t1, project["torque_variation"][:b]).max()),
    }


@script
def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        digital = DigitalLoop(rate=args.rate, noise_q=args.noise_q, noise_qd=args.noise_qd)
        a, per_save, n_save = digital.grid(args.t1)
    except ValueError as e:
        parser.error(str(e))
    if a != 1:
        parser.error(f"--rate {args.rate}: the peers need a rate that is a multiple of {round(1 / SAVE_DT)} Hz")
    out = check_out(args.out)
    n_dev = len(jax.devices())
    threads = args.threads or n_dev
    loop = paper_closed_loop()
    P = loop_parameters(loop)
    x0s = np.asarray(sample_initial_states(jax.random.PRNGKey(args.seed), args.n))
    n_samples = (n_save - 1) * per_save + 1
    substeps = max(1, math.ceil(digital.ts / digital.max_substep - 1e-9))
    eps = np.asarray(jax.vmap(lambda i: sensor_noise(digital, row_key(args.noise_seed, i), n_samples, 2))(
        np.arange(args.n)))  # (n, K + 1, 2, 2): the project's draws, row by row
    setting = f"{args.rate} Hz, noise {args.noise_q:g} rad / {args.noise_qd:g} rad/s, RK4 x{substeps} per sample"
    rows = []

    # The project first: the reference of every comparison.
    runs = [run_rollouts(loop, x0s, args.t1, digital=digital, noise_seed=args.noise_seed, chunk=args.n,
                         progress=False, desc="project") for _ in range(args.repeats + 1)]
    m = runs[0].metrics
    if not np.all(m["success"]):
        print(f"error: project rollouts failed from states {np.flatnonzero(~m['success']).tolist()}; nothing written",
              file=sys.stderr)
        return 2
    q_d1 = np.asarray(PaperReference()(args.t1)[0])
    project = {"q_final": np.asarray(m["final_error"]) + q_d1, "ise": np.asarray(m["ise"]),
               "torque_variation": np.asarray(m["torque_variation"])}
    rows.append(_row("project (montecarlo.run_rollouts, digital)", f"{setting}; {n_dev} devices, lanes {runs[1].lanes}",
                     args.n, args.n, [r.run_s for r in runs[1:]], runs[0].compile_s))

    if "numba" in args.methods:
        import numba

        from .model_numba import digital_batch

        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
        start = time.perf_counter()
        digital_batch(x0s[:2], eps[:2, :3], P, args.rate, substeps, 1, args.noise_q, args.noise_qd)
        compile_s = time.perf_counter() - start
        times, (qs, tv) = timed(lambda: digital_batch(x0s, eps, P, args.rate, substeps, per_save, args.noise_q,
                                                       args.noise_qd), args.repeats)
        row = _row("Numba, prange", f"{setting}; {numba.get_num_threads()} threads", args.n, args.n, times,
                   compile_s)
        rows.append({**row, **_agreement(qs, tv, args.t1, project)})

    for method in ("casadi", "casadi_jit"):
        if method not in args.methods:
            continue
        from .model_casadi import digital_program

        jit = method == "casadi_jit"
        b = args.n if jit else min(args.casadi_subset or args.n, args.n)
        start = time.perf_counter()
        program = digital_program(args.rate, substeps, per_save, n_samples - 1, args.noise_q, args.noise_qd, b,
                                  threads, jit)
        compile_s = time.perf_counter() - start  # building the functions (and, with jit, gcc)
        times, (qs, tv) = timed(lambda b=b, program=program: program(x0s[:b], eps[:b], P), args.repeats)
        name = "CasADi, C code (jit, gcc -O3 -march=native)" if jit else "CasADi SX virtual machine"
        row = _row(f"{name}, mapaccum + map", f"{setting}; {threads} threads", b, args.n, times, compile_s)
        rows.append({**row, **_agreement(qs, tv, args.t1, project)})

    base = rows[0]["rollouts_per_s"]
    for r in rows:
        r["project_speedup"] = base / r["rollouts_per_s"]
    print(table(rows, [("method", "method", ""), ("states_run", "states", "d"), ("rollouts_per_s", "rollouts/s", ".2f"),
                       ("project_speedup", "project is x", ".2f"), ("compile_s", "compile [s]", ".1f"),
                       ("max_rel_ise_diff", "max ISE diff", ".1e"),
                       ("max_abs_q_final_diff_rad", "max q(t1) diff", ".1e")]))
    config = {"n": args.n, "t1": args.t1, "digital": digital.describe(), "noise_seed": args.noise_seed,
              "seed": args.seed, "repeats": args.repeats, "threads": threads, "methods": args.methods,
              "casadi_subset": args.casadi_subset, "samples_per_rollout": n_samples, "substeps": substeps}
    save(out, "digital", config, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
