"""RA-UCB performance (issue 4): exactness and speed against the direct method, the
memory-traffic floor of the exact incremental solver, the every-episode resampling and the
Nyström solver on long runs.

Problem: the synthetic d = 2 continuous-state MDP of ``tests/agents/_synthetic.py`` (H = 10,
|A| = 4, rewards in [0, 1], a terminating hole), m = 50 weak-simulator samples, CVaR_0.1,
RBF kernel (length scale 0.2), beta = 1, delta action kernel, seed 0.

Sections (each runs in its own process, so its peak RSS is its own)::

    reference      T = 120: riskrl's exact solver vs the direct method (full Gram matrix,
                   scikit-learn KernelRidge and fresh variance solves at every step) on the
                   same samples: identical actions? prints ``speedup_vs_reference: <x>``
    exact_once     T = 1000, resample="once": wall time vs the memory-traffic floor, i.e. the
                   bytes the exact method must stream once per episode (the kernel cache:
                   live next states x centers of the next step, 8 bytes each, less the
                   groups of the last step that received no new center: their mu is
                   tracked, so they are not read; counted by the agent,
                   ``cache_bytes_read_``) divided by the machine's streaming bandwidth
                   measured in the same run (best of a numpy sum, a compiled vectorised sum
                   and a tiled BLAS product over 1 GiB, before and after, one thread, as the
                   solver); prints ``floor_ratio: <wall / floor>``, and the products' own
                   time and in-run bandwidth beside the sums', probed every 50 episodes
                   during the run (the probes' time is taken off the wall time)
    exact_once_2threads  the same with n_jobs=2 (the cache products split over both cores);
                   its floor uses the best bandwidth of both cores reading together;
                   prints ``floor_ratio_2threads: <wall / floor>``
    every_episode  T = 1000, resample="every_episode", n_jobs=2 (tiles on both cores)
    nystrom        T = 1000 (returns compared with exact_once's) and T = 10000

Usage::

    python benchmarks/ra_ucb.py --quick            # the reference comparison only
    python benchmarks/ra_ucb.py                    # everything (about an hour here)
    python benchmarks/ra_ucb.py --only exact_once nystrom
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "agents"))

from _reference import DirectRAUCB  # noqa: E402
from _synthetic import SyntheticMDP  # noqa: E402

from riskrl.agents import RAUCB  # noqa: E402
from riskrl.agents._kernels import blas_threads, stream_matmul  # noqa: E402
from riskrl.risk import CVaR  # noqa: E402

AGENT = dict(n_samples=50, beta=1.0, length_scale=0.2, seed=0)
RISK = CVaR(0.1)
SECTIONS = ("reference", "exact_once", "exact_once_2threads", "every_episode", "nystrom")


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def best_gbs(fn, n_bytes: int, repeats: int) -> float:
    """Read bandwidth (GB/s) of ``fn()`` reading ``n_bytes``, best of ``repeats``."""
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return n_bytes / best / 1e9


def sum_gbs(a: np.ndarray, repeats: int) -> float:
    """One-thread read bandwidth (GB/s) of a numpy sum over ``a``, best of ``repeats``."""
    return best_gbs(a.sum, a.nbytes, repeats)


def _compiled_sum():
    """A compiled vectorised sum (numba, fastmath: AVX accumulators), the fastest read of a
    buffer measured here (about 11% above numpy's sum); released GIL."""
    from numba import njit

    @njit(fastmath=True, nogil=True)
    def read(x):
        s = 0.0
        for i in range(x.shape[0]):
            s += x[i]
        return s

    read(np.ones(8))
    return read


def bandwidth_gbs(n_bytes: int = 2**30) -> dict[str, float]:
    """Read bandwidth (GB/s), best of a few repeats: a numpy sum and a compiled vectorised sum
    (one thread), the tiled product of the streamed mode, and both sums on two threads
    reading halves."""
    a = np.ones((n_bytes // 8000) * 1000)
    read, nb = _compiled_sum(), a.nbytes
    out = {"sum": sum_gbs(a, 4), "compiled_sum": best_gbs(lambda: read(a), nb, 4)}
    M = a.reshape(-1, 1000)
    W = np.ones((1000, 5))
    with blas_threads(1):
        out["tiled_gemm"] = best_gbs(lambda: stream_matmul(len(M), lambda s, e: M[s:e], W),
                                     nb, 3)
    half = len(a) // 2
    halves = (slice(0, half), slice(half, None))
    with ThreadPoolExecutor(2) as pool:  # the machine's two cores reading together
        out["sum_2threads"] = best_gbs(lambda: list(pool.map(lambda sl: a[sl].sum(), halves)),
                                       nb, 4)
        out["compiled_sum_2threads"] = best_gbs(
            lambda: list(pool.map(lambda sl: read(a[sl]), halves)), nb, 4)
    return out


def evaluate(agent: RAUCB, n: int = 300, seed: int = 12345) -> tuple[float, float]:
    """Mean and standard error of the greedy policy's return over n fresh episodes."""
    env = SyntheticMDP()
    rets = np.zeros(n)
    obs, _ = env.reset(seed=seed)
    for i in range(n):
        if i:
            obs, _ = env.reset()
        for h in range(env.horizon):
            obs, r, term, trunc, _ = env.step(agent.act(obs, h))
            rets[i] += r
            if term or trunc:
                break
    return float(rets.mean()), float(rets.std(ddof=1) / np.sqrt(n))


def _timed_products() -> list[float]:
    """Wrap the cache products to add up their seconds and bytes ([seconds, bytes], summed
    over threads): the in-run bandwidth of the streaming part, which the floor's best-case
    bandwidth is compared with. Both entry points are wrapped: the products themselves and
    the compiled one-action pass (product plus its column work, which is in L2)."""
    from riskrl.agents import _kernel_cache, _kernel_ovi

    acc = [0.0, 0.0]
    inner = _kernel_cache.block_rows_product
    inner_fold = _kernel_ovi.fold_action_values

    def timed(W, block, n, start, stop, out, compiled=True):
        t = time.perf_counter()
        r = inner(W, block, n, start, stop, out, compiled)
        acc[0] += time.perf_counter() - t  # (one float add per product: no lock needed
        acc[1] += 8.0 * n * (stop - start)  # for a diagnostic figure)
        return r

    def timed_fold(W, block, n, start, stop, *args):
        t = time.perf_counter()
        inner_fold(W, block, n, start, stop, *args)
        acc[0] += time.perf_counter() - t
        acc[1] += 8.0 * n * (stop - start)

    _kernel_cache.block_rows_product = timed
    _kernel_ovi.fold_action_values = timed_fold
    return acc


def _train(T: int, probe_every: int = 0, **kw) -> tuple[RAUCB, dict]:
    """Train on the benchmark problem; with ``probe_every`` the machine's one-thread read
    bandwidth is also measured during the run (a numpy sum and a compiled sum over 256 MiB,
    best of two each, after every ``probe_every`` episodes; their time is taken off the wall
    and CPU times)."""
    agent = RAUCB(SyntheticMDP(), risk=RISK, **{**AGENT, **kw})
    streamed = []
    products = _timed_products()
    probe = np.ones(2**25) if probe_every else None  # (touched before the clock starts)
    read = _compiled_sum() if probe_every else None
    probes, read_probes, probe_time = [], [], [0.0, 0.0]

    def count(ag: RAUCB, t: int) -> None:  # bytes of the whole caches at this backward pass
        L = ag._layers
        streamed.append(sum(L[h].R * L[h + 1].n for h in range(len(L) - 1)) * 8)
        if probe is not None and t % probe_every == probe_every - 1:
            w0, c0 = time.perf_counter(), time.process_time()
            probes.append(sum_gbs(probe, 2))
            read_probes.append(best_gbs(lambda: read(probe), probe.nbytes, 2))
            probe_time[0] += time.perf_counter() - w0
            probe_time[1] += time.process_time() - c0

    s0 = resource.getrusage(resource.RUSAGE_SELF).ru_stime
    c0, t0 = time.process_time(), time.perf_counter()
    hist = agent.learn(T, callback=count)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    wall, cpu = wall - probe_time[0], cpu - probe_time[1]
    sys_s = resource.getrusage(resource.RUSAGE_SELF).ru_stime - s0
    count(agent, T)
    ret = hist.returns
    return agent, {
        "T": T, "wall_s": wall, "cpu_s": cpu,
        # the bytes the products read from the caches (the last step's groups without a new
        # center are not read: their mu is tracked), and what reading every cache whole at
        # every episode would be (the floor's bytes before the tracked last step)
        "bytes_streamed": float(agent.cache_bytes_read_),
        "bytes_whole_caches": float(sum(streamed)),
        # system time: mostly the first touch of fresh pages (the kernel cache)
        "sys_s": sys_s,
        "products_s": products[0],
        "products_gbs": products[1] / max(products[0], 1e-9) / 1e9,
        # one-thread numpy sums during the run (machine noise), if probed
        "inrun_sum_gbs": probes,
        "inrun_sum_gbs_median": float(np.median(probes)) if probes else None,
        # the same with the compiled vectorised sum
        "inrun_read_gbs": read_probes,
        "inrun_read_gbs_median": float(np.median(read_probes)) if read_probes else None,
        "train_return_last_half": float(ret[T // 2:].mean()),
        "train_return_last_half_se": float(ret[T // 2:].std(ddof=1) / np.sqrt(T - T // 2)),
        "cache_gb": agent.cache_bytes_ / 1e9,
    }


def run_reference(T: int = 120) -> dict:
    agent, res = _train(T)
    ref = DirectRAUCB(SyntheticMDP(), RISK, **AGENT)
    c0, t0 = time.process_time(), time.perf_counter()
    with blas_threads(1):  # the same BLAS setting as the agent
        ref.learn(T)
    ref_wall, ref_cpu = time.perf_counter() - t0, time.process_time() - c0
    acts = agent.history_.extra["actions"]
    same = all(list(acts[t, : len(a)]) == a and (acts[t, len(a):] == -1).all()
               for t, a in enumerate(ref.actions))
    probes = np.random.default_rng(0).random((200, 2))
    rel = max(float(np.max(np.abs(agent.q_values(probes, h) - ref.q(h, probes))
                           / np.maximum(1.0, np.abs(ref.q(h, probes))))) for h in range(10))
    return {**res, "reference_wall_s": ref_wall, "reference_cpu_s": ref_cpu,
            "identical_actions": bool(same), "max_rel_q_diff": rel,
            "speedup": ref_wall / res["wall_s"], "speedup_cpu": ref_cpu / res["cpu_s"]}


def run_exact_once(T: int = 1000, n_jobs: int = 1) -> dict:
    bw0 = bandwidth_gbs()
    agent, res = _train(T, probe_every=50, n_jobs=n_jobs)
    bw1 = bandwidth_gbs()
    # The floor uses the best bandwidth the solver's threads could reach: one thread's for
    # n_jobs=1, both cores' for n_jobs=2.
    keys = ("sum", "compiled_sum", "tiled_gemm")
    if n_jobs > 1:
        keys += ("sum_2threads", "compiled_sum_2threads")
    bw = max(max(bw0[k], bw1[k]) for k in keys)
    floor = res["bytes_streamed"] / (bw * 1e9)
    ev = evaluate(agent)
    return {**res, "n_jobs": n_jobs, "bandwidth_gbs_before": bw0, "bandwidth_gbs_after": bw1,
            "floor_bandwidth_gbs": bw, "floor_s": floor, "floor_ratio": res["wall_s"] / floor,
            "floor_whole_caches_s": res["bytes_whole_caches"] / (bw * 1e9),
            "floor_ratio_cpu": res["cpu_s"] / floor, "eval_return": ev}


def run_every_episode(T: int | None = None) -> dict:
    T = int(os.environ.get("RAUCB_EVERY_EPISODE_T", 1000)) if T is None else T
    n_jobs = int(os.environ.get("RAUCB_EVERY_EPISODE_JOBS", 2))
    agent, res = _train(T, resample="every_episode", n_jobs=n_jobs)
    return {**res, "n_jobs": n_jobs, "eval_return": evaluate(agent)}


def run_nystrom(T_cmp: int = 1000, T_long: int = 10000) -> dict:
    agent, res_cmp = _train(T_cmp, solver="nystrom")
    out = {"T1000": {**res_cmp, "eval_return": evaluate(agent)}}
    agent, res = _train(T_long, solver="nystrom")
    out["T10000"] = {**res, "eval_return": evaluate(agent)}
    return out


def _compare_returns(exact: dict, nys: dict) -> None:
    """Nyström vs exact at T = 1000: difference of means and two standard errors."""
    for key, name in (("train_return_last_half", "train"), ("eval_return", "eval")):
        if key == "eval_return":
            (m1, s1), (m2, s2) = exact[key], nys[key]
        else:
            m1, s1, m2, s2 = exact[key], exact[key + "_se"], nys[key], nys[key + "_se"]
        print(f"nystrom_vs_exact_{name}_return: {m2 - m1:+.4f} (2 se {2 * np.hypot(s1, s2):.4f})")


def _child(section: str, out: str) -> None:
    fn = {"reference": run_reference, "exact_once": run_exact_once,
          "exact_once_2threads": lambda: run_exact_once(n_jobs=2),
          "every_episode": run_every_episode, "nystrom": run_nystrom}[section]
    res = fn()
    res["peak_rss_mb"] = peak_rss_mb()
    Path(out).write_text(json.dumps(res, indent=2))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the reference comparison only")
    parser.add_argument("--only", nargs="+", choices=SECTIONS)
    parser.add_argument("--section", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    parser.add_argument("--json", help="write all results to this JSON file")
    parser.add_argument("--every-episode-T", type=int, default=1000,
                        help="T of the every_episode section (default 1000)")
    parser.add_argument("--every-episode-jobs", type=int, default=2,
                        help="n_jobs of the every_episode section (default 2: both cores)")
    args = parser.parse_args()
    if args.section:
        _child(args.section, args.out)
        return
    todo = ["reference"] if args.quick else (args.only or list(SECTIONS))
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "RAUCB_EVERY_EPISODE_T": str(args.every_episode_T),
               "RAUCB_EVERY_EPISODE_JOBS": str(args.every_episode_jobs)}
        for section in todo:
            out = Path(tmp) / f"{section}.json"
            subprocess.run([sys.executable, __file__, "--section", section, "--out", str(out)],
                           check=True, env=env)
            res = results[section] = json.loads(out.read_text())
            print(f"[{section}] " + json.dumps(res), flush=True)
            if section == "reference":
                print(f"identical_actions: {res['identical_actions']}")
                print(f"speedup_vs_reference: {res['speedup']:.1f}")
            if section == "exact_once":
                print(f"exact_once_wall_s: {res['wall_s']:.1f} (system time {res['sys_s']:.1f};"
                      f" products {res['products_s']:.1f} s at {res['products_gbs']:.1f} GB/s;"
                      f" during the run, medians: numpy sum {res['inrun_sum_gbs_median']:.1f},"
                      f" compiled sum {res['inrun_read_gbs_median']:.1f} GB/s)")
                print(f"floor_s: {res['floor_s']:.1f} (reading every cache whole:"
                      f" {res['floor_whole_caches_s']:.1f})")
                print(f"floor_ratio: {res['floor_ratio']:.2f}")
            if section == "exact_once_2threads":
                print(f"exact_once_2threads_wall_s: {res['wall_s']:.1f}")
                print(f"floor_2threads_s: {res['floor_s']:.1f}")
                print(f"floor_ratio_2threads: {res['floor_ratio']:.2f}")
            if section == "every_episode":
                print(f"every_episode_wall_s: {res['wall_s']:.1f}")
            if section == "nystrom":
                print(f"nystrom_T10000_wall_s: {res['T10000']['wall_s']:.1f}")
                if "exact_once" in results:
                    _compare_returns(results["exact_once"], res["T1000"])
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
