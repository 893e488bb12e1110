"""Scenario limits (docs/reliability.md): hostile or broken scenario files end in one line, never a traceback.

Each case goes through ``cmda check`` in this process (``cmda.cli.main``): it must return 2 with exactly
one line on stderr that names the file, and print no traceback, within a generous per-case limit enforced
by SIGALRM (not a timing assert). The fuzz builds a few hundred mutants of ``scenarios/wingrock.yaml``
(alias bombs, deep nesting, huge horizons and dimensions, ``inf``/``nan``, duplicate keys, booleans for
numbers, truncations, random byte edits) from a fixed seed.

The plausible-but-slow shapes and extreme magnitudes (``shapes.py``: ``B = [[1], [0.05]]``, nearly
uncontrollable ``B``, unstable ``A`` with long horizons, weights over 24 decades, ``dt``/``epsilon``/
``beta``/``Qf`` at 1e+-300, and a seeded fuzz of linear models) each run in a subprocess killed after
180 s: ``cmda check`` and the build step of ``cmda run`` must agree (both refuse with one line, or check
says runnable and the build succeeds).
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

from cmda import cli
from cmda.scenario.errors import ScenarioError
from cmda.scenario.load import load_experiment

ROOT = Path(__file__).resolve().parents[4]
BASE = (ROOT / "scenarios" / "wingrock.yaml").read_text()
CASE_S = 30  # seconds per case (SIGALRM), generous for a loaded 2-core machine (a case takes milliseconds here)
SHAPE_S = 180  # seconds per shape (subprocess timeout; a hang, not a speed): cmda check and the build of cmda run
# together; the slowest, B-1-0.05-gov-5000, solves its governors twice in ~20 s of CPU (benchmarks/check_time.py)


class CaseTimeout(Exception):
    pass


@contextmanager
def _limit(seconds: int, name: str):
    def fire(signum, frame):  # noqa: ARG001
        raise CaseTimeout(f"{name}: not done within {seconds} s")

    old = signal.signal(signal.SIGALRM, fire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def _bomb(levels: int = 9, width: int = 9) -> str:
    lines = ["l0: &l0 [" + ", ".join(["1"] * width) + "]"]
    for i in range(1, levels):
        lines.append(f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * width) + "]")
    return "\n".join(lines) + "\n"


def _sub(old: str, new: str) -> str:
    assert old in BASE, old
    return BASE.replace(old, new, 1)


NAMED = {
    "alias-bomb": _bomb(),
    "alias-bomb-inside-scenario": BASE + "extra: " + "\n".join("  " + ln for ln in ("\n" + _bomb(8)).splitlines()),
    "deep-list": "a: " + "[" * 5000 + "]" * 5000 + "\n",
    "deep-mapping": "".join("  " * i + f"k{i}:\n" for i in range(200)) + "  " * 200 + "v: 1\n",
    "mpc-horizon-5000": _sub("mpc: {horizon: 20", "mpc: {horizon: 5000"),
    "mpc-horizon-1e6": _sub("mpc: {horizon: 20", "mpc: {horizon: 1000000"),
    "governor-horizon-1e7": _sub("governor: {horizon: 100", "governor: {horizon: 10000000"),
    "dt-inf": _sub("dt: 0.05", "dt: .inf"),
    "dt-nan": _sub("dt: 0.05", "dt: .nan"),
    "steps-bool": _sub("steps: 300", "steps: yes"),
    "duplicate-key": _sub("dt: 0.05", "dt: 0.05\ndt: 0.1"),
    "huge-file": "# " + "x" * (2 << 20) + "\n",
    "not-a-mapping": "- 1\n- 2\n",
    "empty": "",
    "binary": "\x00\x01\x02 : [\n",
}


def _check_one(tmp_path: Path, name: str, text: str, capsys) -> str:
    p = tmp_path / f"{name}.yaml"
    p.write_text(text)
    with _limit(CASE_S, name):
        rc = cli.main(["check", str(p)])
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert "Traceback" not in err and "Traceback" not in out, f"{name}: {err}"
    if rc in (0, 1) and not err.strip():  # a valid file: check printed its report (1: an assumption fails)
        return "ok"
    assert rc == 2, f"{name}: rc {rc}: {err}"
    assert len(lines) == 1 and lines[0].startswith(f"cmda: {p.name}"), f"{name}: {err!r}"
    assert len(lines[0]) < 600, f"{name}: the error prints too much of the value: {lines[0][:200]}..."
    return lines[0]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", sorted(NAMED))
def test_hostile_files_are_one_line(name, tmp_path, capsys):
    line = _check_one(tmp_path, name, NAMED[name], capsys)
    assert line != "ok", f"{name} was accepted"


def test_the_named_limits_say_what_is_wrong(tmp_path):
    expect = {
        "alias-bomb": "alias expansion",
        "deep-list": "levels of nesting",
        "mpc-horizon-1e6": "mpc.horizon",
        "governor-horizon-1e7": "governor.horizon",
        "dt-inf": "dt: expected a finite number",
        "steps-bool": "steps",
        "duplicate-key": "expected unique keys",
        "huge-file": "at most",
    }
    for name, want in expect.items():
        p = tmp_path / f"{name}.yaml"
        p.write_text(NAMED[name])
        with pytest.raises(ScenarioError) as e:
            load_experiment(p)
        assert want in str(e.value), (name, str(e.value))


def _mutants(n: int, seed: int = 13) -> list[tuple[str, str]]:
    rng = random.Random(seed)
    lines = BASE.splitlines()
    numbers = ["1e308", "-1e308", ".inf", "-.inf", ".nan", "0", "-1", "1e-320", "true", "no", "null", "[]", "{}",
               "'x'", "99999999999999999999", "*undefined", "&a 1", "[1, [2, [3]]]"]
    out = []
    for i in range(n):
        kind = rng.randrange(7)
        ls = list(lines)
        j = rng.randrange(len(ls))
        if kind == 0:  # a value replaced
            if ":" in ls[j]:
                k, _, _ = ls[j].partition(":")
                ls[j] = f"{k}: {rng.choice(numbers)}"
        elif kind == 1:  # a line duplicated (duplicate key, or a list item more)
            ls.insert(j, ls[j])
        elif kind == 2:  # truncated
            ls = ls[:j]
        elif kind == 3:  # random bytes edited
            s = ls[j]
            if s:
                p = rng.randrange(len(s))
                ls[j] = s[:p] + rng.choice("[]{}:&*!|>-#'\"%@`,?\t") + s[p + 1:]
        elif kind == 4:  # an alias bomb appended at the end (top-level keys the schema does not know)
            ls += _bomb(rng.randrange(4, 10), rng.randrange(4, 10)).splitlines()
        elif kind == 5:  # deep nesting inside a value
            if ":" in ls[j]:
                k, _, _ = ls[j].partition(":")
                d = rng.choice([40, 500, 3000])
                ls[j] = f"{k}: " + "[" * d + "1" + "]" * d
        else:  # a size far out of range
            key = rng.choice(["horizon", "steps", "dt", "beta", "epsilon", "w_bound"])
            big = rng.choice(["1e9", "1e15", "-1e9", ".inf", "100000"])
            ls = [re.sub(rf"\b{key}: [^,}}\n]+", f"{key}: {big}", ln) for ln in ls]
        out.append((f"m{i:03d}-k{kind}", "\n".join(ls) + "\n"))
    return out


@pytest.mark.timeout(600)
def test_fuzz_a_few_hundred_mutants(tmp_path, capsys):
    results = {"ok": 0, "error": 0}
    t0 = time.monotonic()
    for name, text in _mutants(240):
        r = _check_one(tmp_path, name, text, capsys)
        results["ok" if r == "ok" else "error"] += 1
    assert results["error"] > 160, results  # most mutants are broken; each one said so in one line
    print(f"\n{sum(results.values())} mutants checked in {time.monotonic() - t0:.1f} s")


def _shape(tmp_path: Path, name: str, text: str) -> dict:
    """``cmda check`` and the build step of ``cmda run`` on one shape, in a subprocess killed after SHAPE_S."""
    from shapes import CHILD

    p = tmp_path / f"{name}.yaml"
    p.write_text(text)
    try:
        r = subprocess.run([sys.executable, "-c", CHILD, str(p)], capture_output=True, text=True, timeout=SHAPE_S)
    except subprocess.TimeoutExpired:
        raise AssertionError(f"{name}: cmda check + build not done within {SHAPE_S} s") from None
    assert r.returncode == 0 and r.stdout.strip(), f"{name}: {r.stderr[-2000:]}"
    return json.loads(r.stdout.strip().splitlines()[-1])


_DONE: dict[str, dict] = {}  # name -> result: every shape is a pure function of its text, run once per session


def _shapes(tmp_path: Path, texts: dict[str, str]) -> dict[str, dict]:
    """:func:`_shape` of every shape, as many subprocesses at a time as there are CPUs (each is bounded by
    SHAPE_S on its own); a shape that fails to run is an AssertionError naming it."""
    from concurrent.futures import ThreadPoolExecutor

    todo = {n: t for n, t in texts.items() if n not in _DONE}
    with ThreadPoolExecutor(max_workers=max(1, os.cpu_count() or 1)) as pool:
        futs = {n: pool.submit(_shape, tmp_path, n, t) for n, t in todo.items()}
        errors = []
        for n, f in futs.items():
            try:
                _DONE[n] = f.result()
            except AssertionError as exc:
                errors.append(str(exc))
    assert not errors, errors
    return {n: _DONE[n] for n in texts}


def _agree(name: str, res: dict) -> str:
    """check and run agree: both refuse with one line, or check passes (0, or 1 for a failing assumption that
    leaves the governor feasible) and the build succeeds. Returns the outcome."""
    c, run = res["check"], res["run"]
    err = c["stderr"].strip()
    assert "Traceback" not in err and not run.startswith("crashed"), (name, err, run)
    if c["rc"] == 2:
        assert len(err.splitlines()) == 1 and err.startswith(f"cmda: {name}.yaml: "), (name, err)
        assert run.startswith("refused: "), (name, "check refused, run built", err)
        return "refused"
    assert not err, (name, err)
    runnable = c["stdout_tail"] and c["stdout_tail"][0].endswith("; runnable")
    if runnable:
        assert run == "built", (name, "check says runnable, run's build:", run)
        return "built"
    assert run.startswith("refused: "), (name, "check says not runnable, run's build:", run)
    return "not runnable"


SHAPES = sorted(__import__("shapes").NAMED)


@pytest.mark.timeout(len(SHAPES) * (SHAPE_S + 5))
def test_plausible_shapes_and_extreme_magnitudes_check_and_run_agree(tmp_path):
    import shapes

    res = _shapes(tmp_path, {n: shapes.NAMED[n] for n in SHAPES})
    bad = []
    for name in SHAPES:
        try:
            _agree(name, res[name])
        except AssertionError as exc:
            bad.append(f"{name}: {exc}")
    assert not bad, bad


def test_the_physical_ranges_say_why(tmp_path):
    """The issue's magnitudes are refused by name with the reason (before anything is run)."""
    import shapes

    expect = {"dt-1e-300": "dt: expected >= 1e-06 s (no node keeps",
              "epsilon-1e300": "adaptation.epsilon: expected <= delta_phi^2",
              "beta-1e300": "mpc.beta x Qf: expected lambda_max <= 1e+12",
              "Qf-1e300": "mpc.Qf: expected lambda_max(Qf) <= 1e+12",
              "Gamma-1e-300": "adaptation.Gamma: expected lambda_min >= 1e-12",
              "A-unstable-mpc-500": "governor infeasible"}
    got = _shapes(tmp_path, {n: shapes.NAMED[n] for n in expect})
    for name, want in expect.items():
        res = got[name]
        assert want in res["run"], (name, res["run"])
        assert res["check"]["rc"] in (1, 2), (name, res["check"])


def test_the_issue_shape_is_refused_with_the_shortest_horizon(tmp_path):
    """``B = [[1], [0.05]]`` (274 s before): the governor is decided by the linear program, and the shortest
    feasible horizon is reported; with that horizon check says runnable and the build succeeds."""
    import shapes

    got = _shapes(tmp_path, {n: shapes.NAMED[n] for n in ("B-1-0.05", "B-1-0.05-gov-900")})
    res = got["B-1-0.05"]
    assert res["check"]["rc"] == 1 and "NOT runnable" in res["check"]["stdout_tail"][0], res
    assert _agree("B-1-0.05-gov-900", got["B-1-0.05-gov-900"]) == "built"


@pytest.mark.timeout(40 * (SHAPE_S + 5))
def test_seeded_fuzz_of_linear_shapes_check_and_run_agree(tmp_path):
    import shapes

    seen: dict[str, int] = {}
    for name, res in _shapes(tmp_path, shapes.fuzz(24)).items():
        out = _agree(name, res)
        seen[out] = seen.get(out, 0) + 1
    assert seen.get("refused", 0) and seen.get("not runnable", 0), seen  # the draw covers both kinds of refusal
