"""Synthetic cmda telemetry for the dashboard tests (a helper module, not a test file).

* :func:`synthetic_stream` builds a deterministic list of ``(key, bytes)`` telemetry samples
  (real :mod:`cmda.messages` encoded with :func:`cmda.codec.encode`) for some agents and steps;
* run as a script, it publishes that stream on a Zenoh session and writes what it sent
  (count + sha256 over keys and payloads, in order) as JSON, so a run with a dashboard
  attached can be compared with a run without one.

    python tests/integration/_telemetry_fixture.py --run-id R --connect tcp/127.0.0.1:P \
        --agents a1,a2 --steps 200 --period 0.002 --out sent.json
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time

import numpy as np

from cmda.wire import codec, keys
from cmda.wire import messages as msg

D, M = 2, 1          # state and input dimension of the synthetic agents
T0 = 1_700_000_000.0  # fixed send_time origin: the stream is byte-for-byte reproducible


def _hdr(run: str, sender: str, seq: int, step: int, dt: float) -> msg.Header:
    return msg.Header(msg.PROTOCOL_VERSION, run, sender, seq, step, T0 + step * dt)


def per_step(run: str, agents: list[str], step: int, *, dt: float = 0.01, seq: int = 1) -> list[tuple[str, bytes]]:
    """The telemetry of one step: per agent AgentTelemetry, CoordinatorTelemetry, two LinkTelemetry."""
    out = []
    t = step * dt
    for n, a in enumerate(agents):
        ph = 0.7 * n
        x = np.array([np.sin(t * 3 + ph), np.cos(t * 2 + ph)]) * (1 + 0.1 * n)
        neg_W = np.array([[0.8 + 0.1 * n, -0.4]])
        K = neg_W * (1 - np.exp(-t * 2)) + 0.05 * np.sin(t * 7 + ph)
        u_m = np.array([-0.5 * x[0]])
        u_a = (K @ x).ravel()
        tel = msg.AgentTelemetry(
            _hdr(run, a, seq, step, dt), t, x, np.array([0.0, 0.0]), np.array([0.0]), u_m, u_a,
            np.clip(u_m + u_a, -1, 1), K, float(np.linalg.norm(K - neg_W)), float(np.sum((K - neg_W) ** 2)),
            step % 3 if step % 17 == 0 else 0, bool(step % 23 == 0), step // 40, 0.4 + 0.1 * np.sin(t * 5))
        out.append((keys.telemetry(run, "agent", a), codec.encode(tel)))
        ct = msg.CoordinatorTelemetry(_hdr(run, "coordinator", seq, step, dt), a, 2.0 + np.sin(t + ph),
                                      2.5 + np.sin(t + ph), True, False, step // 60, len(agents))
        out.append((keys.telemetry(run, "coordinator", "coordinator"), codec.encode(ct)))
        for direction, loss, delay in (("up", 0.05, 5.0), ("down", 0.1, 8.0)):
            sent = step + 1
            dropped = int(sent * loss)
            lt = msg.LinkTelemetry(_hdr(run, "coordinator", seq, step, dt), f"{a}/{direction}", sent,
                                   sent - dropped, dropped, 0, step % 3, dropped / sent,
                                   delay + 2.0 * np.sin(t * 4 + ph))
            out.append((keys.telemetry(run, "link", f"{a}-{direction}"), codec.encode(lt)))
    return out


def preamble(run: str, agents: list[str], *, dt: float = 0.01, steps: int = 100) -> list[tuple[str, bytes]]:
    """AgentInfo (bounds, -W), DesignInfo (tightened sets) and a join event per agent."""
    out = []
    for n, a in enumerate(agents):
        info = msg.AgentInfo(_hdr(run, a, 1, 0, dt), np.array([-2.0, -np.inf]), np.array([2.0, np.inf]),
                             np.array([-1.0]), np.array([1.0]), np.array([[0.8 + 0.1 * n, -0.4]]), dt, steps)
        out.append((keys.telemetry(run, "agent_info", a), codec.encode(info)))
        design = msg.DesignInfo(_hdr(run, "coordinator", 1, 0, dt), a, np.array([-1.8, -5.0]),
                                np.array([1.8, 5.0]), np.array([-0.8]), np.array([0.8]), np.zeros((3, D)),
                                np.zeros((2, M)))
        out.append((keys.telemetry(run, "design", a), codec.encode(design)))
        ev = msg.Event(_hdr(run, "coordinator", 1, 0, dt), "info", f"agent {a} joined at step 0")
        out.append((keys.telemetry(run, "event", "coordinator"), codec.encode(ev)))
    return out


def synthetic_stream(run: str, agents: list[str], steps: int, *, dt: float = 0.01) -> list[tuple[str, bytes]]:
    out = preamble(run, agents, dt=dt, steps=steps)
    for k in range(steps):
        out += per_step(run, agents, k, dt=dt, seq=k + 1)
        if k == steps // 2:
            ev = msg.Event(_hdr(run, "a1", k, k, dt), "warn", f"deadline missed at step {k}")
            out.append((keys.telemetry(run, "event", "a1"), codec.encode(ev)))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--run-id", required=True)
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--listen", action="append", default=[])
    p.add_argument("--agents", default="a1,a2")
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--period", type=float, default=0.0, help="sleep between steps [s]")
    p.add_argument("--wait-peer", type=float, default=10.0, help="wait for a Zenoh peer at most this long [s]")
    p.add_argument("--settle", type=float, default=0.3, help="sleep after the peer appeared [s]")
    p.add_argument("--go-file", metavar="PATH", help="wait (at most 60 s) until PATH exists before publishing")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    from cmda.transport.zenoh import ZenohTransport

    agents = args.agents.split(",")
    tr = ZenohTransport("fixture", listen=args.listen or None, connect=args.connect or None)
    h = hashlib.sha256()
    count = 0
    try:
        print("fixture: session open", flush=True)
        end = time.monotonic() + args.wait_peer
        while args.wait_peer > 0 and not list(tr.session.info.peers_zid()) and time.monotonic() < end:
            time.sleep(0.02)
        if args.go_file:
            print("fixture: waiting for the go file", flush=True)
            end = time.monotonic() + 60
            while not os.path.exists(args.go_file) and time.monotonic() < end:
                time.sleep(0.02)
        time.sleep(args.settle)
        print("fixture: publishing", flush=True)

        def send(items: list[tuple[str, bytes]]) -> None:
            nonlocal count
            for key, payload in items:
                tr.publish(key, payload)
                h.update(key.encode() + b"\0" + len(payload).to_bytes(4, "little") + payload)
                count += 1

        send(preamble(args.run_id, agents, steps=args.steps))
        for k in range(args.steps):
            send(per_step(args.run_id, agents, k, seq=k + 1))
            if k % 10 == 0:
                print(f"fixture: step {k}", flush=True)
            if args.period:
                time.sleep(args.period)
        time.sleep(0.3)  # let the last samples leave before the session closes
    finally:
        tr.close()
    with open(args.out, "w") as f:
        json.dump({"count": count, "sha256": h.hexdigest(), "steps": args.steps, "agents": agents}, f)
    print(f"fixture: done count={count}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
