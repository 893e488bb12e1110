"""The observation -> command round trip through cmda against a raw Zenoh ping-pong (issue #22), as a ratio.

Both between two processes on loopback, plain TCP peers (``--insecure``'s sessions, :func:`zenoh_config`),
with the payload sizes of wing-rock (an encoded ``Observation``, d = 2, m = 1, answered by an encoded
``Command``, N = 20), in one command, in alternating blocks so that load on this shared machine hits both:

* ``raw``: process B answers every sample on ``obs`` with the command's bytes from its Zenoh callback;
  process A publishes, waits (a ``threading.Event`` set by its callback), repeats.
* ``cmda``: process B is a :class:`coordinator.node.CoordinatorNode` serving through its process driver
  (``run``: callback -> inbox -> node thread -> decode, validate, schedule, solve, encode, publish), its solve
  stubbed out (a fixed plan: the benchmark is the loop, not the QP); process A does what an agent does
  around it: builds and encodes an ``Observation``, publishes it, its callback enqueues the reply and its
  thread takes it from the queue and accepts it (:func:`cmda.wire.validate.accept`).

``PYTHONPATH`` at another checkout (run from its folder) measures that checkout's coordinator and inbox (the
"before" of docs/performance.md). ``--profile DIR`` also writes cProfile statistics of both cmda processes
(``coordinator.pstats``, ``agent.pstats``) for a separate run of ``--profile-n`` round trips.

    flock /tmp/cmda-heavy.lock .venv/bin/python benchmarks/roundtrip.py [--blocks 6 --per-block 500] [--out DIR]

Writes ``runs/benchmarks/roundtrip.json`` (``--out DIR``).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.append(str(ROOT))  # after PYTHONPATH: --before runs another checkout's cmda
sys.path.insert(0, str(Path(__file__).resolve().parent))

RUN = "bench-rt"
AID = "a1"


def _pct(v: list[float], q: float) -> float:
    s = sorted(v)
    return s[min(len(s) - 1, int(q * len(s)))]


def _payloads() -> tuple[bytes, bytes]:
    import numpy as np

    from cmda.wire import codec
    from cmda.wire import messages as msg

    h = msg.Header(msg.PROTOCOL_VERSION, RUN, AID, 1, 1, time.time())
    obs = msg.Observation(h, np.array([0.1, -0.2]), np.zeros(1), 1, 0, np.zeros(1), 0, False)
    hc = msg.Header(msg.PROTOCOL_VERSION, RUN, "coordinator", 1, 1, time.time())
    cmd = msg.Command(hc, "0123456789abcdef", 1, 1, np.zeros((20, 1)), np.zeros((21, 2)), np.zeros(2),
                      np.zeros(1), True, 0.1, False)
    return codec.encode(obs), codec.encode(cmd)


# --------------------------------------------------------------------------- the answering process (B)

def serve_raw(listen: str) -> None:
    from cmda.transport.zenoh import ZenohTransport
    from cmda.wire import keys

    _, cmd = _payloads()
    tr = ZenohTransport("pong", listen=[listen])
    k_cmd = keys.cmd(RUN, AID)
    pub = tr._publisher(k_cmd)
    tr.subscribe(keys.obs(RUN, AID), lambda k, p: pub.put(cmd))
    print("ready", ROOT, flush=True)
    sys.stdin.read()  # until the driver closes our stdin
    tr.close()


def serve_cmda(listen: str, profile: str | None) -> None:
    import numpy as np

    from cmda.node.clock import RealtimeClock
    from cmda.scenario.load import load_experiment
    from cmda.transport.zenoh import ZenohTransport
    from coordinator.controller import CommandPlan
    from coordinator.mpc import MpcResult
    from coordinator.node import CoordinatorNode

    exp = load_experiment(str(ROOT / "scenarios" / "wingrock.yaml"))
    tr = ZenohTransport("coordinator", listen=[listen])
    node = CoordinatorNode(exp, tr, RUN, clock=RealtimeClock(exp.dt, exp.runtime.deadline))
    N = exp.agent(AID).mpc.horizon
    fixed = MpcResult(np.zeros((N, 1)), np.zeros((N + 1, 2)), True, "stub", 0.0, 0)

    def stub(jobs):  # the solve stubbed out: the benchmark is the loop around it
        return [CommandPlan(j.step, fixed, j.joined.ref.x_at(j.step), j.joined.ref.u_at(j.step)) for j in jobs]

    if hasattr(node, "batcher"):
        node.batcher.solve = stub
    else:  # a coordinator before issue #22 (``PYTHONPATH`` at an older checkout): its per-agent solve stubbed
        for s in node.served.values():
            s.ctrl.command = lambda joined, step, x, u_a, previous: CommandPlan(step, fixed, joined.ref.x_at(step),
                                                                                 joined.ref.u_at(step))
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    import coordinator

    print("ready", Path(coordinator.__file__).resolve().parents[1], flush=True)
    if profile:
        import cProfile

        cProfile.runctx("node.run(stop, wake=0.05)", globals(), {"node": node, "stop": stop}, profile)
    else:
        node.run(stop, wake=0.05)
    tr.close()


# --------------------------------------------------------------------------- the asking process (A)

def ask(kind: str, connect: str, blocks: int, per_block: int, profile: str | None) -> None:
    import numpy as np

    from cmda.transport.zenoh import ZenohTransport
    from cmda.wire import codec, keys, validate
    from cmda.wire import messages as msg

    obs_bytes, _ = _payloads()
    tr = ZenohTransport("ping", listen=[], connect=[connect])
    k_obs = keys.obs(RUN, AID)
    pub = tr._publisher(k_obs)
    if kind == "raw":
        got = threading.Event()
        tr.subscribe(keys.cmd(RUN, AID), lambda k, p: got.set())

        def once(step: int) -> None:
            got.clear()
            pub.put(obs_bytes)
            if not got.wait(5.0):
                raise TimeoutError("no answer")
    else:
        from cmda.node.base import NodeBase

        inbox = NodeBase(RUN, AID).inbox  # the inbox a node of this checkout has (cmda.node.base)
        tr.subscribe(keys.cmd(RUN, AID), lambda k, p: inbox.put((k, p)))
        x, z1 = np.array([0.1, -0.2]), np.zeros(1)
        seq = [0]

        def once(step: int) -> None:
            seq[0] += 1
            h = msg.Header(msg.PROTOCOL_VERSION, RUN, AID, seq[0], step, time.time())
            pub.put(codec.encode(msg.Observation(h, x, z1, step - 1, 0, z1, 0, False)))
            while True:
                _, p = inbox.get(timeout=5.0)
                m = validate.accept(p, expect=(msg.Command, msg.FallbackLaw, msg.FinalAck), run_id=RUN,
                                    sender="coordinator")
                if isinstance(m, msg.Command) and m.start_step == step:
                    return

    if not tr.wait_matched(k_obs, 60.0):  # (an older checkout's transport has no has_subscribers)
        raise TimeoutError("nobody answers")
    step = 0
    for _ in range(200 if kind == "raw" else 1):  # warm-up (the cmda one: the join, governor included)
        once(step)
        step += 1
    for _ in range(200):
        once(step)
        step += 1

    def timed() -> list[float]:
        nonlocal step
        out = []
        for _ in range(per_block):
            t = time.perf_counter()
            once(step)
            out.append((time.perf_counter() - t) * 1e3)
            step += 1
        return out

    if profile:
        import cProfile

        prof = cProfile.Profile()
        prof.enable()
        timed()
        prof.disable()
        prof.dump_stats(profile)
        print("[]", flush=True)
    else:
        for _ in range(blocks):
            print(",".join(f"{v:.5f}" for v in timed()), flush=True)
    tr.close()


# --------------------------------------------------------------------------- the driver

def _pair(kind: str, blocks: int, per_block: int, profile_dir: Path | None = None,
          checkout: Path | None = None) -> list[list[float]]:
    """One pair of processes; ``checkout``: run both with that checkout's cmda (PYTHONPATH, from its folder)."""
    from cmda.transport.base import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    me = [sys.executable, str(Path(__file__).resolve())]
    prof_b = prof_a = []
    if profile_dir is not None:
        prof_b = ["--profile-file", str(profile_dir / "coordinator.pstats")]
        prof_a = ["--profile-file", str(profile_dir / "agent.pstats")]
    env, cwd = None, None
    if checkout is not None:
        env, cwd = {**os.environ, "PYTHONPATH": str(checkout)}, str(checkout)
    b = subprocess.Popen([*me, "--role", f"serve-{kind}", "--endpoint", ep, *prof_b], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True, env=env, cwd=cwd)
    try:
        assert b.stdout is not None
        ready = b.stdout.readline().split()
        assert ready[:1] == ["ready"], ready
        if checkout is not None and kind == "cmda":
            assert ready[1] == str(checkout), f"expected the code of {checkout}, got {ready[1]}"
        a = subprocess.run([*me, "--role", f"ask-{kind}", "--endpoint", ep, "--blocks", str(blocks),
                            "--per-block", str(per_block), *prof_a], capture_output=True, text=True, timeout=600,
                           env=env, cwd=cwd)
        if a.returncode != 0:
            raise RuntimeError(a.stderr[-2000:])
    finally:
        if b.stdin is not None:
            b.stdin.close()
        b.wait(30)
    return [[float(v) for v in line.split(",")] for line in a.stdout.split() if line and line != "[]"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--role", default="driver")
    ap.add_argument("--endpoint")
    ap.add_argument("--blocks", type=int, default=6)
    ap.add_argument("--per-block", type=int, default=500)
    ap.add_argument("--rounds", type=int, default=2, help="raw, cmda pairs of processes, alternated")
    ap.add_argument("--profile", type=Path, metavar="DIR", help="also profile both cmda processes into DIR")
    ap.add_argument("--profile-n", type=int, default=2000)
    ap.add_argument("--profile-file")
    ap.add_argument("--before", type=Path, metavar="DIR",
                    help="also measure the cmda round trip of the checkout in DIR, interleaved "
                         "(git archive C | tar -x -C DIR)")
    from _out import add_out_argument, write_result

    add_out_argument(ap)
    args = ap.parse_args()
    if args.role == "serve-raw":
        serve_raw(args.endpoint)
        return 0
    if args.role == "serve-cmda":
        serve_cmda(args.endpoint, args.profile_file)
        return 0
    if args.role.startswith("ask-"):
        ask(args.role[4:], args.endpoint, args.blocks, args.per_block, args.profile_file)
        return 0
    res: dict[str, list[float]] = {"raw": [], "cmda": []}
    if args.before is not None:
        res["cmda_before"] = []
    block_ratios: list[float] = []
    before_ratios: list[float] = []
    load0 = os.getloadavg()
    for _ in range(args.rounds):
        raw = _pair("raw", args.blocks, args.per_block)
        cm = _pair("cmda", args.blocks, args.per_block)
        res["raw"] += [v for blk in raw for v in blk]
        res["cmda"] += [v for blk in cm for v in blk]
        block_ratios += [statistics.median(c) / statistics.median(r) for r, c in zip(raw, cm)]
        if args.before is not None:
            old = _pair("cmda", args.blocks, args.per_block, checkout=args.before.resolve())
            res["cmda_before"] += [v for blk in old for v in blk]
            before_ratios += [statistics.median(c) / statistics.median(r) for r, c in zip(raw, old)]
    out = {"date": time.strftime("%Y-%m-%d %H:%M"), "cpus": os.cpu_count(), "load_before": load0,
           "load_after": os.getloadavg(), "payload_bytes": [len(p) for p in _payloads()],
           "blocks": args.blocks * args.rounds, "per_block": args.per_block}
    for k, v in res.items():
        out[k] = {"p50_ms": statistics.median(v), "p90_ms": _pct(v, 0.9), "p99_ms": _pct(v, 0.99), "n": len(v)}
    out["ratio_p50"] = out["cmda"]["p50_ms"] / out["raw"]["p50_ms"]
    out["ratio_block_medians"] = statistics.median(block_ratios)
    if args.before is not None:
        out["before"] = str(args.before)
        out["ratio_p50_before"] = out["cmda_before"]["p50_ms"] / out["raw"]["p50_ms"]
        out["ratio_block_medians_before"] = statistics.median(before_ratios)
    print(f"raw zenoh ping-pong: p50 {out['raw']['p50_ms']:.3f} ms, p99 {out['raw']['p99_ms']:.3f} ms")
    print(f"cmda round trip (solve stubbed): p50 {out['cmda']['p50_ms']:.3f} ms, p99 {out['cmda']['p99_ms']:.3f} ms")
    print(f"ratio of medians {out['ratio_p50']:.2f}, median of block ratios {out['ratio_block_medians']:.2f}")
    if args.before is not None:
        print(f"before ({args.before}): p50 {out['cmda_before']['p50_ms']:.3f} ms, ratio of medians "
              f"{out['ratio_p50_before']:.2f}, median of block ratios {out['ratio_block_medians_before']:.2f}")
    if args.profile is not None:
        args.profile.mkdir(parents=True, exist_ok=True)
        _pair("cmda", 1, args.profile_n, args.profile)
        out["profile"] = str(args.profile)
        print(f"profiles in {args.profile}")
    path = write_result(args.out, "roundtrip", out)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
