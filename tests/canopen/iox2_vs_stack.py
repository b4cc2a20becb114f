#!/usr/bin/env python3
"""iceoryx2's own command-line tools (`iox2`, crate iceoryx2-cli, the version of iceoryx2 in
Cargo.lock) against a live porter stack, with the config file `porter-status iox2-config --dir`
writes (docs/topics.md, "iceoryx2's own tools see porter").

    tests/canopen/iox2_vs_stack.py PORTER_BIN_DIR IOX2_BIN_DIR OUT_DIR

Run by tests/canopen/live_run.py after `--`, with the stack's PORTER_IOX2_ROOT and
PORTER_CONFIG; IOX2_BIN_DIR holds `iox2` and the `iox2-<command>` programs it dispatches to
(tests/canopen/iox2-cli installs them). Before the stack starts (it then writes to
$LIVE_RUN_READY_FD) it reads porter's tables, has `porter-status iox2-config --dir
OUT_DIR/iox2` write config/iceoryx2.toml for the root, and copies the iox2 programs to a
temporary directory (in the guest a tmpfs of its own: no page fault served over virtiofs while
the stack runs, see live_run.py). Then, from OUT_DIR/iox2, against the live stack (JSON output,
kept in OUT_DIR/iox2/*.json):

  - `iox2 node list` (until every node of the run is there): exactly the nodes of porter's
    process table (crates/porter-topics, `porter-topics-peer processes`) but `status` (the run
    starts no status CLI), each alive, its pid a process of the table's program;
  - `iox2 service hz --timeout HZ_TIMEOUT_S porter/sensor_frame`: the rate measured by iox2 is
    the registry's rate at the run's configuration (control, can.control_rate_hz) within
    HZ_TOLERANCE, over at least HZ_MIN_WINDOW_S;
  - `iox2 service list`: every service of porter's topic registry, each a publish-subscribe and
    an event service, and no other porter service;

and, from a directory without the file and a HOME without one, `iox2 service list` and `iox2
node list` see none of porter's services and nodes (iceoryx2's default root and prefix: what
the issue's new user saw).

Prints `iox2-check: ok: ...` per check, `iox2-check: FAIL: ...` and exits 1 on the first that
fails.
"""

import atexit
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from rig import Checks, porter_tables, topic_rate_hz  # noqa: E402

HZ_TOPIC = "porter/sensor_frame"
HZ_TIMEOUT_S = 3
# `iox2 service hz` times each sample's arrival in its own process (not real-time, polling every
# 100 µs) and reports 1 / the mean of the n intervals between the samples it got, i.e.
# n / (t_last − t_first). That is the publisher's rate but for (measured in the instruction-count
# guest, 6 runs: 250.347-250.395 Hz over 744-746 intervals, +0.14 to +0.16 %):
#   - the publisher's history sample, handed over with its next one (the shortest interval
#     measured is 0.00 ms): one interval too many, +1/n (+0.13 % at n = 746; below +0.16 % at
#     the 2.5 s window asked, n ≥ 625);
#   - the difference of the first and the last arrival delay over the window: the reader,
#     behind the stack's SCHED_FIFO processes, was late by up to ~13 ms (its longest interval
#     12.1-17.4 ms against the 4 ms period), so at most 13 ms / 2.5 s = 0.52 %;
#   - canio's SYNC, on its timer on the guest's instruction-count clock: on its grid.
# Together below 0.7 %: HZ_TOLERANCE 1 %. A publisher off its rate by more (canio skipping the
# SYNC cycles a stall swallows, the shipped 500 Hz instead of the run's 250 Hz) fails it.
HZ_TOLERANCE = 0.01
HZ_MIN_WINDOW_S = 2.5
NODES_TIMEOUT_S = 60
NOT_IN_RUN = {"status"}  # processes of the table this run does not start
# The program of a role: the run's motion source is `porter-sim scenario stand`.
ROLE_PROGRAM = {"motion": "porter-sim"}

TIMES = []  # (command, seconds) of each iox2 run

CHECK = Checks("iox2-check")
fail, ok = CHECK.fail, CHECK.ok


def iox2(env, cwd, *args, timeout=60):
    """`iox2 ARGS -f JSON` in `cwd`: (parsed stdout, stderr); fails on a non-zero exit."""
    argv = ["iox2", *args[:2], "--format", "JSON", *args[2:]]
    t0 = time.monotonic()
    try:
        r = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        fail(f"`{' '.join(argv)}` did not end in {timeout} s")
    TIMES.append((" ".join(args[:2]), time.monotonic() - t0))
    if r.returncode != 0:
        fail(f"`{' '.join(argv)}` in {cwd}: exit {r.returncode}\n{r.stdout}\n{r.stderr}")
    return json_values(r.stdout, argv), r.stderr


def json_values(text, argv):
    """The JSON values printed one after the other (`service hz` prints one a second)."""
    dec, i, out = json.JSONDecoder(), 0, []
    text = text.strip()
    while i < len(text):
        try:
            v, j = dec.raw_decode(text, i)
        except json.JSONDecodeError as e:
            fail(f"`{' '.join(argv)}` printed no JSON at {i}: {e}\n{text}")
        out.append(v)
        i = j
        while i < len(text) and text[i].isspace():
            i += 1
    return out


def save(out_dir, name, value):
    with open(os.path.join(out_dir, name), "w") as f:
        json.dump(value, f, indent=2)


def services_of(listing):
    """`iox2 service list`: {(pattern, name)}."""
    return {(pattern, name) for entry in listing for pattern, name in entry.items()}


def main(bin_dir, iox2_bin_dir, out_dir):
    root = os.environ.get("PORTER_IOX2_ROOT")
    config_path = os.environ.get("PORTER_CONFIG")
    if not root or not config_path:
        fail("PORTER_IOX2_ROOT and PORTER_CONFIG must name the live stack's root and configuration")
    with open(config_path, "rb") as f:
        cfg = tomllib.load(f)
    try:
        topics, processes = porter_tables(bin_dir)
    except RuntimeError as e:
        fail(f"porter's tables: {e}")
    services = {t["service"] for t in topics}
    work = os.path.join(out_dir, "iox2")
    os.makedirs(work, exist_ok=True)
    env = dict(os.environ)

    wrote = subprocess.run([os.path.join(bin_dir, "porter-status"), "iox2-config", "--dir", work],
                           capture_output=True, text=True, timeout=60, env=env)
    if wrote.returncode != 0:
        fail(f"porter-status iox2-config --dir {work}: exit {wrote.returncode}\n{wrote.stderr}")
    toml_path = os.path.join(work, "config", "iceoryx2.toml")
    with open(toml_path, "rb") as f:
        written = tomllib.load(f)
    if written.get("global", {}).get("root-path") != root:
        fail(f"{toml_path}: [global] root-path {written.get('global', {}).get('root-path')!r}, the stack's is {root!r}")
    ok(f"porter-status iox2-config --dir wrote {toml_path}: root-path {root}, prefix "
       f"{written['global'].get('prefix')}")
    bins = tempfile.mkdtemp(prefix="iox2-bin-")
    atexit.register(shutil.rmtree, bins, True)
    for b in os.listdir(iox2_bin_dir):
        shutil.copy2(os.path.join(iox2_bin_dir, b), bins)
    # Only these and the system's programs: iox2 0.10 runs `cargo metadata` on every call when
    # cargo is on PATH (it looks for development builds of its commands in cargo's target
    # directory), measured 2-3 s of the guest's clock per call inside porter's workspace.
    env["PATH"] = f"{bins}:/usr/bin:/bin"
    ready = os.environ.get("LIVE_RUN_READY_FD")
    if ready is not None:
        with os.fdopen(int(ready), "w") as f:
            f.write("ready\n")

    # The nodes: the stack's processes start within a second, the scenario player's and the
    # recorder's too; listed until all are there.
    want = {p["process"]: ROLE_PROGRAM.get(p["process"], p["program"].split()[0])
            for p in processes if p["process"] not in NOT_IN_RUN}
    live_t0 = t0 = time.monotonic()
    while True:
        [nodes], _ = iox2(env, work, "node", "list")
        alive = {n.get("name") for n in nodes["details"] if n.get("state") == "Alive"}
        if set(want) <= alive or time.monotonic() - t0 > NODES_TIMEOUT_S:
            break
        time.sleep(0.2)
    save(work, "node_list.json", nodes)
    names = sorted(n.get("name") or "?" for n in nodes["details"])
    if sorted(want) != names:
        fail(f"iox2 node list: nodes {names}, porter's process table (but {sorted(NOT_IN_RUN)}) "
             f"{sorted(want)}: {json.dumps(nodes)}")
    for n in nodes["details"]:
        if n.get("state") != "Alive":
            fail(f"iox2 node list: node {n.get('name')} is {n.get('state')}: {n}")
        try:
            exe = os.path.basename(os.readlink(f"/proc/{n.get('pid')}/exe"))
        except OSError:
            exe = None
        if exe != want[n["name"]] or n.get("executable") != want[n["name"]]:
            fail(f"iox2 node list: node {n['name']} pid {n.get('pid')} executable {n.get('executable')!r} "
                 f"(the pid runs {exe!r}), the process table's program is {want[n['name']]!r}")
    ok(f"iox2 node list: {nodes['num']} nodes, porter's processes {', '.join(f'{k} ({v})' for k, v in want.items())}, "
       "each alive with the pid of a process of its program")

    row = next(t for t in topics if t["service"] == HZ_TOPIC)
    nominal = topic_rate_hz(row, cfg)
    if nominal is None:
        fail(f"{HZ_TOPIC}: registry rate {row['rate']!r} has no nominal rate to compare with")
    stats, _ = iox2(env, work, "service", "hz", "--timeout", str(HZ_TIMEOUT_S), HZ_TOPIC,
                    timeout=HZ_TIMEOUT_S + 60)
    save(work, "service_hz.json", stats)
    if not stats:
        fail(f"iox2 service hz {HZ_TOPIC}: no sample in {HZ_TIMEOUT_S} s")
    hz = stats[-1]
    window_s = hz["window"] * hz["avg_s"]
    if window_s < HZ_MIN_WINDOW_S:
        fail(f"iox2 service hz {HZ_TOPIC}: {hz['window']} intervals over {window_s:.2f} s, fewer than "
             f"the {HZ_MIN_WINDOW_S} s the bound needs: {hz}")
    if abs(hz["rate_hz"] / nominal - 1) > HZ_TOLERANCE:
        fail(f"iox2 service hz {HZ_TOPIC}: {hz['rate_hz']:.3f} Hz, the registry's rate "
             f"({row['rate'].split()[0]}) at this configuration {nominal} Hz ± {HZ_TOLERANCE:.0%}: {hz}")
    ok(f"iox2 service hz {HZ_TOPIC}: {hz['rate_hz']:.3f} Hz over {hz['window']} intervals "
       f"({window_s:.2f} s; {hz['min_s'] * 1e3:.2f}–{hz['max_s'] * 1e3:.2f} ms, sd {hz['std_dev_s'] * 1e3:.2f} ms), "
       f"the registry's {nominal} Hz within {HZ_TOLERANCE:.0%} ({(hz['rate_hz'] / nominal - 1):+.3%})")

    [listing], _ = iox2(env, work, "service", "list")
    save(work, "service_list.json", listing)
    seen = services_of(listing)
    missing = sorted(f"{pat}({s})" for s in services for pat in ("PublishSubscribe", "Event")
                     if (pat, s) not in seen)
    extra = sorted(f"{pat}({s})" for pat, s in seen if s.startswith("porter/") and s not in services)
    if missing or extra:
        fail(f"iox2 service list: missing {missing}, not in porter's registry {extra}; listed {sorted(seen)}")
    ok(f"iox2 service list: the {len(services)} services of porter's registry, each PublishSubscribe "
       f"and Event ({len(seen)} entries)")

    # Without porter's file: a working directory and a HOME without one (XDG_CONFIG_HOME unset).
    with tempfile.TemporaryDirectory(prefix="iox2-none-") as bare:
        bare_env = {k: v for k, v in env.items() if k != "XDG_CONFIG_HOME"}
        bare_env["HOME"] = bare
        [listing], err_s = iox2(bare_env, bare, "service", "list")
        [nodes], err_n = iox2(bare_env, bare, "node", "list")
    etc = "/etc/iceoryx2/iceoryx2.toml"
    theirs = sorted(s for _, s in services_of(listing) if s in services or s.startswith("porter/"))
    their_nodes = sorted(n.get("name") for n in nodes["details"] if n.get("name") in want)
    if theirs or their_nodes:
        fail(f"iox2 without porter's config lists porter's services {theirs} and nodes {their_nodes}")
    # The problem the file solves: with no file iox2 says it falls back to iceoryx2's defaults.
    if not os.path.exists(etc) and "No config file was loaded" not in err_s + err_n:
        fail(f"iox2 without a config file (no {etc}): no 'No config file was loaded' warning:\n{err_s}{err_n}")
    ok(f"iox2 without porter's config (in {bare}, HOME there): none of porter's services or nodes "
       f"({len(listing)} services, {nodes['num']} nodes), "
       + (f"{etc} read" if os.path.exists(etc) else "'No config file was loaded': iceoryx2's default root"))
    took = ", ".join(f"{c} {t:.2f}" for c, t in TIMES)
    print(f"iox2-check: all checks passed ({time.monotonic() - live_t0:.1f} s against the live stack; "
          f"iox2 runs [s]: {took})", flush=True)


if __name__ == "__main__":
    if len(sys.argv) != 4:
        print(__doc__, file=sys.stderr)
        sys.exit(2)
    main(*sys.argv[1:])
