"""A wing-rock agent written from the documentation alone (issue #21): no cmda, agent or coordinator import.

Every constant and rule below cites the section it comes from: ``P§n`` is docs/protocol.md section n,
``S`` docs/scenarios.md, ``R`` docs/reproduction.md. It imports only the standard library, numpy, yaml
(to read the scenario file, P§13.1 / S) and zenoh (P§1, P§14). It serves one agent of a lockstep run
without emulated links (``links:`` absent, P§9), the case the documentation specifies bit for bit.

    python foreign_agent.py SCENARIO --id a1 --run-id RUN --connect tcp/127.0.0.1:7447 --out a1.npz
        [--tls CERTS_DIR] [--steps T] [--wait 60]

Exit status 0 after the coordinator acknowledged the final observation (P§6.5, FinalAck), 3 if it did
not within the lease (P§4.12), 2 if no coordinator token came within --wait, 4 if a command stayed
away for runtime.coordinator_timeout (P§8).
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import json
import queue
import re
import struct
import sys
import time
from pathlib import Path

import numpy as np
import yaml
import zenoh

# ----------------------------------------------------------------------------------------- the wire, P§3-§4

MAGIC = b"CM"                  # P§3: "CM", 0x43 0x4D
PROTOCOL_VERSION = 3           # P§4 Header.version; P§11
OBSERVATION, COMMAND, FINAL_ACK = 1, 2, 12   # P§3 type ids
COORDINATOR = "coordinator"    # P§4 Header.sender of the coordinator


class Writer:
    """P§3: little-endian i64, f64, u8 bools, u16-length UTF-8 strings, arrays as rank u8 + u32 dims + f64."""

    def __init__(self, type_id: int):
        self.b = bytearray(MAGIC + struct.pack("<B", type_id))

    def i64(self, v: int) -> "Writer":
        self.b += struct.pack("<q", int(v))
        return self

    def f64(self, v: float) -> "Writer":
        self.b += struct.pack("<d", float(v))
        return self

    def bool(self, v: bool) -> "Writer":
        self.b += struct.pack("<B", 1 if v else 0)
        return self

    def str(self, s: str) -> "Writer":
        data = s.encode("utf-8")
        self.b += struct.pack("<H", len(data)) + data
        return self

    def array(self, a: np.ndarray) -> "Writer":
        a = np.asarray(a, dtype=float)
        self.b += struct.pack("<B", a.ndim) + struct.pack(f"<{a.ndim}I", *a.shape)
        self.b += np.ascontiguousarray(a, dtype="<f8").tobytes()   # row-major (C) order
        return self

    def header(self, run: str, sender: str, seq: int, step: int) -> "Writer":
        # P§4 Header: version, run_id, sender, seq, step, send_time (seconds since the epoch)
        return self.i64(PROTOCOL_VERSION).str(run).str(sender).i64(seq).i64(step).f64(time.time())


class Reader:
    def __init__(self, data: bytes):
        self.d, self.o = data, 0

    def take(self, n: int) -> bytes:
        if self.o + n > len(self.d):
            raise ValueError("truncated")
        out = self.d[self.o:self.o + n]
        self.o += n
        return out

    def i64(self) -> int:
        return struct.unpack("<q", self.take(8))[0]

    def f64(self) -> float:
        return struct.unpack("<d", self.take(8))[0]

    def bool(self) -> bool:
        return self.take(1) != b"\x00"   # P§3: any non-zero byte is true

    def str(self) -> str:
        (n,) = struct.unpack("<H", self.take(2))
        return self.take(n).decode("utf-8")

    def array(self) -> np.ndarray:
        (r,) = struct.unpack("<B", self.take(1))
        if r > 4:
            raise ValueError("rank > 4")
        dims = struct.unpack(f"<{r}I", self.take(4 * r))
        n = int(np.prod(dims)) if r else 1
        return np.frombuffer(self.take(8 * n), dtype="<f8").astype(float).reshape(dims)

    def header(self) -> dict:
        h = dict(version=self.i64(), run_id=self.str(), sender=self.str(), seq=self.i64(), step=self.i64(),
                 send_time=self.f64())
        if h["version"] != PROTOCOL_VERSION:   # P§11: a decoder accepts exactly its own version
            raise ValueError(f"version {h['version']}")
        return h

    def end(self) -> None:
        if self.o != len(self.d):              # P§3: a decoder must consume the payload exactly
            raise ValueError("trailing bytes")


def decode(data: bytes) -> tuple[int, dict] | None:
    """A ``Command`` or a ``FinalAck`` (P§4.2, P§4.12); None for any other type (P§3: dropped)."""
    if data[:2] != MAGIC or len(data) < 3:
        raise ValueError("magic")
    kind = data[2]
    r = Reader(data)
    r.take(3)
    if kind == COMMAND:
        c = dict(header=r.header(), incarnation=r.str(), plan_id=r.i64(), start_step=r.i64(), u_plan=r.array(),
                 x_plan=r.array(), x_ref=r.array(), u_ref=r.array(), ok=r.bool(), solve_ms=r.f64(),
                 predicted=r.bool(), term=r.i64())
    elif kind == FINAL_ACK:
        c = dict(header=r.header(), incarnation=r.str())
    else:
        return None   # FallbackLaw (10): this agent has no fallback in a lossless lockstep run (P§13.4)
    r.end()
    return kind, c


def observation(run: str, aid: str, seq: int, step: int, x, u_a, plan_id: int, index: int, u_m, source: int,
                final: bool) -> bytes:
    """P§4.1 Observation, fields in declaration order."""
    w = Writer(OBSERVATION).header(run, aid, seq, step).array(x).array(u_a).i64(plan_id).i64(index)
    return bytes(w.array(u_m).i64(source).bool(final).b)


# ----------------------------------------------------------------------------------------- the scenario, S

def matrix(v, rows: int, cols: int) -> np.ndarray:
    """P§13.1 (S): a scalar s means s I, a flat list the diagonal, a nested list the matrix."""
    a = np.asarray(v, dtype=float)
    if a.ndim == 0:
        return float(a) * np.eye(rows, cols)
    if a.ndim == 1 and rows == cols and a.size == rows:
        return np.diag(a)
    return a.reshape(rows, cols)


def beta(x1: float, x2: float) -> list:
    """P§13.2 (R, Example 2): beta = [x1, x2, |x1| x2, |x2| x1, x1^3]; x1^3 as the power function."""
    return [x1, x2, abs(x1) * x2, abs(x2) * x1, x1 ** 3]


class Plant:
    """The agent's constants and its numeric core (P§13.2-§13.3)."""

    def __init__(self, scn: dict, aid: str):
        spec = next(a for a in scn["agents"] if a["id"] == aid)
        m_ = scn["model"]
        if m_["kind"] != "linear" or scn["features"]["kind"] != "wingrock" or scn.get("links"):
            raise SystemExit("foreign agent: only a linear model with wingrock features and no links")
        self.A = np.asarray(m_["A"], dtype=float)            # P§13.1
        self.B = np.asarray(m_["B"], dtype=float)
        d, m = self.B.shape
        self.d, self.m = d, m
        self.dt = float(scn["dt"])                           # P§13.1
        self.steps = int(scn["steps"])
        f = scn["features"]
        self.s_in = float(f.get("input_scale", 1.0))        # P§13.1 s_in
        self.s_out = float(f.get("output_scale", 1.0))      # P§13.1 s_out
        c = f.get("threshold", "auto")
        if c == "auto":
            # P§13.2: threshold_fraction * max_X ||beta(s_in x)||_inf, at the corner (max|x1|, max|x2|)
            lo, hi = scn["constraints"]["x"]["lo"], scn["constraints"]["x"]["hi"]
            a1 = self.s_in * max(abs(float(lo[0])), abs(float(hi[0])))
            a2 = self.s_in * max(abs(float(lo[1])), abs(float(hi[1])))
            c = float(f.get("threshold_fraction", 0.1)) * float(np.max(np.abs(beta(a1, a2))))
        self.c = float(c)
        q = 5                                               # P§13.2: five features
        # P§13.2: the plant's disturbance is (disturbance_scale * W) phi, W scaled once
        self.W = float(f.get("disturbance_scale", 1.0)) * matrix(spec["W"], m, q)   # P§13.3 (3): W_s = s_W W
        u = scn["constraints"]["u"]                          # P§13.1 U
        self.u_lo, self.u_hi = np.asarray(u["lo"], dtype=float), np.asarray(u["hi"], dtype=float)
        ad = scn.get("adaptation", {})
        self.Gamma = matrix(ad.get("Gamma", 1.0), m, m)     # P§13.1 Gamma (m x m)
        self.eps = float(ad.get("epsilon", 1.0))            # P§13.1 epsilon
        self.Gamma_inv = np.linalg.inv(self.Gamma)          # P§13.3 V_a
        self.B_pinv = np.linalg.pinv(self.B)                # P§13.3: B^+ (Moore-Penrose)
        self.x = np.asarray(spec["x0"], dtype=float)        # P§13.1 x_0
        self.K = np.zeros((m, q))                           # P§13.1: K_0 = 0
        self.horizon = int(scn["mpc"]["horizon"])           # N, P§4.2
        rt = scn.get("runtime", {}) or {}
        self.lease = float(rt.get("lease", 2.0))                              # P§13.1, P§4.12
        self.coordinator_timeout = float(rt.get("coordinator_timeout", 10.0))  # P§13.1, P§8

    def phi(self, x: np.ndarray, t: float) -> np.ndarray:
        """P§13.2: output_scale * sat_c(beta(input_scale * x)), sat_c clips each entry to [-c, c]."""
        x1, x2 = self.s_in * x[0], self.s_in * x[1]
        return self.s_out * np.clip(np.array(beta(x1, x2), dtype=float), -self.c, self.c)

    def V_a(self, K: np.ndarray) -> float:
        """P§13.3 / R: V_a(K) = tr((K + W)^T Gamma^-1 (K + W))."""
        Kt = K + self.W
        return float(np.trace(Kt.T @ self.Gamma_inv @ Kt))

    def step(self, t: int, u_m: np.ndarray) -> dict:
        """P§13.3, one step from (x_t, K_t) with the MPC component u^m_t."""
        x, K = self.x, self.K
        phi = self.phi(x, t * self.dt)
        u_a = K @ phi                                       # P§13.3 (1): u^a_t = K_t phi(x_t, t)
        u_raw = u_m + u_a
        u = np.clip(u_raw, self.u_lo, self.u_hi)           # P§13.3 (2): u_t = sat_U(u^m_t + u^a_t)
        saturated = bool(np.any(np.abs(u - u_raw) > 1e-12))  # P§13.3 (2)
        x_next = self.A @ x + self.B @ (u + self.W @ phi)   # P§13.3 (3): the plant, W already scaled
        # P§13.3 (4): the innovation u~ = u^a + B^+ (x_{t+1} - (A x_t + B u_t)); (5): the weight update
        u_tilde = u_a + self.B_pinv @ (x_next - (self.A @ x + self.B @ u))
        K_next = K - (self.Gamma @ np.outer(u_tilde, phi)) / (self.eps + float(phi @ phi))
        self.x, self.K = x_next, K_next
        return dict(x=x, K=K, u_a=u_a, u=u, saturated=saturated)


# ----------------------------------------------------------------------------------------- zenoh, P§14

def session_id(cert_pem: Path) -> str:
    """P§14.2: 32 hex digits of SHA-256 of the certificate's DER; a leading 0 is replaced by 1."""
    text = cert_pem.read_text()
    b64 = re.search(r"-----BEGIN CERTIFICATE-----(.+?)-----END CERTIFICATE-----", text, re.S).group(1)
    h = hashlib.sha256(base64.b64decode("".join(b64.split()))).hexdigest()[:32]
    return "1" + h[1:] if h[0] == "0" else h


def zenoh_config(connect: str, tls: Path | None, aid: str, lease_ms: int) -> zenoh.Config:
    conf = zenoh.Config()
    if tls is None:   # P§14.1 insecure: a peer
        settings = {"mode": "peer", "connect/endpoints": [connect], "listen/endpoints": ["tcp/127.0.0.1:0"],
                    "scouting/multicast/enabled": False, "transport/link/tx/lease": lease_ms}
    else:             # P§14.2 secured: a mutual-TLS client of the coordinator's router
        cert, key = tls / f"agent-{aid}.pem", tls / f"agent-{aid}.key"
        settings = {"mode": "client", "id": session_id(cert), "connect/endpoints": [connect],
                    "listen/endpoints": [], "scouting/multicast/enabled": False,
                    "transport/link/tx/lease": lease_ms,
                    "transport/link/protocols": ["tls"],
                    "transport/link/tls/root_ca_certificate": str(tls / "ca.pem"),
                    "transport/link/tls/connect_certificate": str(cert),
                    "transport/link/tls/connect_private_key": str(key),
                    "transport/link/tls/enable_mtls": True}
    for k, v in settings.items():
        conf.insert_json5(k, json.dumps(v))
    return conf


# ----------------------------------------------------------------------------------------- the agent, P§2, §6, §7

def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario")
    ap.add_argument("--id", required=True)
    ap.add_argument("--run-id", required=True)
    ap.add_argument("--connect", required=True)
    ap.add_argument("--tls", type=Path)
    ap.add_argument("--steps", type=int)
    ap.add_argument("--wait", type=float, default=60.0)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    scn = yaml.safe_load(Path(a.scenario).read_text())
    plant = Plant(scn, a.id)
    T = a.steps if a.steps is not None else plant.steps
    run, aid = a.run_id, a.id
    k_obs, k_cmd = f"cmda/{run}/obs/{aid}", f"cmda/{run}/cmd/{aid}"                      # P§2
    k_token, k_coord = f"cmda/{run}/alive/agent/{aid}", f"cmda/{run}/alive/coordinator/*"  # P§2

    inbox: queue.Queue = queue.Queue()   # zenoh's callbacks only enqueue
    alive: set[str] = set()              # incarnations whose token is alive (P§2, last chunk of the token)
    session = zenoh.open(zenoh_config(a.connect, a.tls, aid, int(plant.lease * 1000)))
    try:
        # P§2 declaration order: the cmd subscriber first, then wait for the coordinator's token
        sub = session.declare_subscriber(k_cmd, lambda s: inbox.put(("cmd", s.payload.to_bytes())))

        def on_token(s) -> None:
            inc = str(s.key_expr).rsplit("/", 1)[-1]
            inbox.put(("token", (inc, s.kind == zenoh.SampleKind.PUT)))

        live = session.liveliness().declare_subscriber(k_coord, on_token, history=True)
        pub = session.declare_publisher(k_obs, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        following: str | None = None      # P§4.2: one incarnation at a time
        held_plan = -1                    # P§4.2: keep a plan only if plan_id is greater
        rejected = 0

        def handle(item) -> tuple[int, dict] | None:
            nonlocal rejected
            kind, v = item
            if kind == "token":
                inc, up = v
                (alive.add if up else alive.discard)(inc)
                return None
            try:
                got = decode(v)
            except (ValueError, UnicodeDecodeError, struct.error):
                rejected += 1
                return None
            if got is not None and got[1]["header"]["sender"] != COORDINATOR:
                rejected += 1
                return None
            return got

        t_end = time.monotonic() + a.wait
        while not alive:
            left = t_end - time.monotonic()
            if left <= 0:
                print(f"foreign agent {aid}: no coordinator for run {run!r}", file=sys.stderr)
                return 2
            try:
                handle(inbox.get(timeout=left))
            except queue.Empty:
                pass
        token = session.liveliness().declare_token(k_token)        # P§7 (1.), P§2: after the coordinator's token
        seq = 0
        rows: dict[str, list] = {k: [] for k in ("x", "K", "u_mpc", "u_adapt", "u", "saturated", "source",
                                                 "x_ref", "u_ref")}
        last = dict(plan_id=-1, index=-1, u_m=np.zeros(plant.m), source=-1)   # P§4.1 at t = 0
        for t in range(T + 1):
            final = t == T
            seq += 1                                              # P§4: +1 per header, starting at 1
            u_a = plant.K @ plant.phi(plant.x, t * plant.dt)      # P§4.1: K_t phi(x_t, t), also when final
            pub.put(observation(run, aid, seq, t, plant.x, u_a, last["plan_id"], last["index"], last["u_m"],
                                last["source"], final))
            deadline = time.monotonic() + (plant.lease if final else plant.coordinator_timeout)
            cmd = None
            while cmd is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    if final:   # P§4.12: no ack within the lease: leave anyway
                        print(f"foreign agent {aid}: no FinalAck within {plant.lease:g} s", file=sys.stderr)
                        np.savez(a.out, **_arrays(rows, plant))
                        return 3
                    print(f"foreign agent {aid}: no command for step {t}", file=sys.stderr)
                    return 4
                try:
                    got = handle(inbox.get(timeout=left))
                except queue.Empty:
                    continue
                if got is None:
                    continue
                kind, msg = got
                if following is None and msg["incarnation"] in alive:
                    following = msg["incarnation"]                # P§4.2 / security.md §5: adopt the first
                if msg["incarnation"] != following:
                    continue
                if final:
                    if kind == FINAL_ACK:                     # P§4.12: the ack of the followed incarnation
                        cmd = msg
                    continue
                if kind != COMMAND or msg["plan_id"] <= held_plan:
                    continue
                if not msg["plan_id"] == msg["start_step"] == msg["header"]["step"]:   # P§4.2
                    rejected += 1
                    continue
                held_plan = msg["plan_id"]
                if msg["start_step"] == t and msg["u_plan"].shape == (plant.horizon, plant.m):
                    cmd = msg
            if final:
                break
            u_m = cmd["u_plan"][0]    # P§6.3: fresh command, x_plan[0] = x_t: applied as sent
            out = plant.step(t, u_m)
            for k, v in (("x", out["x"]), ("K", out["K"]), ("u_mpc", u_m), ("u_adapt", out["u_a"]), ("u", out["u"]),
                         ("saturated", out["saturated"]), ("source", 0), ("x_ref", cmd["x_ref"]),
                         ("u_ref", cmd["u_ref"])):
                rows[k].append(v)
            last = dict(plan_id=cmd["plan_id"], index=t - cmd["start_step"], u_m=u_m, source=0)
        np.savez(a.out, **_arrays(rows, plant), rejected=np.int64(rejected))
        token.undeclare()
        live.undeclare()
        sub.undeclare()
        return 0
    finally:
        session.close()


def _arrays(rows: dict[str, list], p: Plant) -> dict[str, np.ndarray]:
    """The trajectory in the layout of ``cmda run``'s trajectories.npz (x, K, V_a: one entry more)."""
    T = len(rows["u"])
    Ks = [*rows["K"], p.K]
    return {"t": np.arange(T + 1) * p.dt, "x": np.array([*rows["x"], p.x]).reshape(T + 1, p.d),
            "u_mpc": np.array(rows["u_mpc"]).reshape(T, p.m), "u_adapt": np.array(rows["u_adapt"]).reshape(T, p.m),
            "u": np.array(rows["u"]).reshape(T, p.m), "K": np.array(Ks).reshape(T + 1, p.m, -1),
            "V_a": np.array([p.V_a(K) for K in Ks]), "source": np.array(rows["source"], dtype=np.int8),
            "saturated": np.array(rows["saturated"], dtype=bool),
            "x_ref": np.array(rows["x_ref"]).reshape(T, p.d), "u_ref": np.array(rows["u_ref"]).reshape(T, p.m)}


if __name__ == "__main__":
    sys.exit(main())
