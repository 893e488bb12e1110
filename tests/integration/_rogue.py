"""A scripted Zenoh session for the security tests (a helper process, not a test file).

    python tests/integration/_rogue.py SPEC.json

SPEC: ``{"settings": {zenoh config path: value}, "wait_go": bool, "puts": [[key, hex payload], ...],
"tokens": [key, ...], "subs": [key expr, ...], "rate_hz": float, "max_s": float}``.

It prints ``WAITING`` (if ``wait_go``: it then opens only when it reads ``go`` on stdin, so that the
moment it connects is the test's), then ``READY <zid>`` or ``OPEN-FAILED <error>``; once open it declares
the tokens and subscribers and puts every payload with ``session.put`` (not a declared publisher: a put is
sent whether or not a subscriber is known) ``rate_hz`` times a second until it reads ``stop`` or ``max_s``
passes, then prints ``RESULT {"sent": n, "received": {key: count}}`` (samples it received, its own
included: a session sees its own puts locally) and closes.
"""

from __future__ import annotations

import json
import sys
import threading
import time


def main() -> None:
    import zenoh

    spec = json.loads(open(sys.argv[1]).read())
    if spec.get("wait_go"):
        print("WAITING", flush=True)
        if sys.stdin.readline().strip() != "go":
            return
    conf = zenoh.Config()
    for k, v in spec["settings"].items():
        conf.insert_json5(k, json.dumps(v))
    try:
        session = zenoh.open(conf)
    except Exception as exc:  # noqa: BLE001 - reported to the test
        print("OPEN-FAILED " + str(exc).splitlines()[0], flush=True)
        return
    received: dict[str, int] = {}
    lock = threading.Lock()

    def on_sample(s) -> None:
        with lock:
            received[str(s.key_expr)] = received.get(str(s.key_expr), 0) + 1

    handles = [session.declare_subscriber(k, on_sample) for k in spec.get("subs", [])]
    handles += [session.liveliness().declare_token(k) for k in spec.get("tokens", [])]
    puts = [(k, bytes.fromhex(p)) for k, p in spec.get("puts", [])]
    stop = threading.Event()

    def read_stop() -> None:
        for line in sys.stdin:
            if line.strip() == "stop":
                break
        stop.set()

    threading.Thread(target=read_stop, daemon=True).start()
    print(f"READY {session.info.zid()}", flush=True)
    sent = 0
    t_end = time.monotonic() + float(spec.get("max_s", 60))
    period = 1.0 / float(spec.get("rate_hz", 50))
    try:
        while not stop.is_set() and time.monotonic() < t_end:
            for k, p in puts:
                session.put(k, p)
                sent += 1
            stop.wait(period)
        time.sleep(0.2)
        with lock:
            got = dict(received)
        print("RESULT " + json.dumps({"sent": sent, "received": got}), flush=True)
    finally:
        for h in reversed(handles):
            try:
                h.undeclare()
            except Exception:  # noqa: BLE001
                pass
        session.close()


if __name__ == "__main__":
    main()
