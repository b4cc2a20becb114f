#!/usr/bin/env python3
"""The one live run of the whole stack that tests/canopen's ecosystem checks share: the robot
standing on vcan0, its bus recorded by can-utils' `candump -L`, its topics by `porter-record`,
and a check run against the stack while it stands.

    tests/canopen/live_run.py PORTER_SIM OUT_DIR [CONFIG] [-- CMD ARGS...]

Run it where vcan0 exists (tests/canopen/run brings up a guest for it). On an iceoryx2 root of
its own (rig.scratch_env), in this order:

  1. CMD, if given, with the run's PORTER_IOX2_ROOT and PORTER_CONFIG: a check against the live
     stack (tests/canopen/iox2_vs_stack.py), its output passed through. It prepares while
     nothing runs yet and writes a line to the file descriptor $LIVE_RUN_READY_FD when it is
     ready for the stack (the run waits for it): the robot stands for 5 s only, and a program
     paged in over the guest's virtiofs meanwhile is idle time that moves the stack's timer
     phases on the instruction-count clock (tests/perf/gate);
  2. `candump -L -d -r BYTES -T MS vcan0` > OUT_DIR/candump.log;
  3. `porter-record record OUT_DIR/stand.mcap --quiet`, stderr to OUT_DIR/record.log: before
     the stack, so every process's first output is in the file (the run waits for its
     "recording" line);
  4. `porter-sim up --iface vcan0 --out OUT_DIR/up`: the simulated robot and the stack, until
     SIGTERM (stdout and stderr to OUT_DIR/up.log, each process's log in OUT_DIR/up/logs);
  5. `porter-sim scenario stand --out OUT_DIR/up`: the motion source; it waits for the stack to
     be ready, holds the robot still for 5 s and ends (OUT_DIR/scenario.log).

Once the scenario and CMD have ended: SIGTERM to the recorder (it finishes the file and prints
its totals), then to `porter-sim up`, which stops the stack and fails when anything is left
under the root (a node of CMD's too); candump ends QUIET_MS after the bus went quiet. The stack
runs at the rates the vcan suite runs it at in a guest (porter-e2e's GUEST_RATES:
`control_rate_hz = 250`, `rate_hz = 500`: one emulated core does not carry the shipped 500 Hz
loop and the MPC), written to OUT_DIR/porter.toml.

Prints `live-run: ok: ...`, or `live-run: FAIL: ...` and exits 1 when a process of the run
fails. The checks on what it leaves in OUT_DIR: candump_vs_dbc.py --log OUT_DIR/candump.log
OUT_DIR/porter.toml, mcap_vs_recorder.py.
"""

import os
import re
import select
import signal
import subprocess
import sys
import time

sys.path.insert(0, HERE := os.path.dirname(os.path.abspath(__file__)))
from rig import Checks, scratch_env  # noqa: E402

IFACE = "vcan0"
ROOT = os.path.normpath(os.path.join(HERE, "../.."))
# porter-e2e GUEST_RATES (tests/e2e/src/lib.rs): the stack's rates in an emulated guest.
GUEST_RATES = {"control_rate_hz": "250.0", "rate_hz": "500.0"}
RCVBUF_BYTES = 64 << 20
QUIET_MS = 5000
MCAP = "stand.mcap"
# Seconds: the recorder's start-up, the scenario (stack ready, then 5 s standing) and CMD, each
# stopped process. Generous: in the instruction-count guest the whole run takes ~6 s of its
# clock.
START_S, RUN_S, STOP_S = 60, 300, 60

CHECK = Checks("live-run")
fail, ok = CHECK.fail, CHECK.ok


def guest_config(config_path, out_dir):
    """The configuration at `config_path` with GUEST_RATES, each changed line commented."""
    text = open(config_path).read()
    for key, value in GUEST_RATES.items():
        pat = re.compile(rf"^{key} = .*$", re.M)
        if not pat.search(text):
            fail(f"{config_path}: no line `{key} = ...`")
        text = pat.sub(f"{key} = {value}  # the emulated guest's rate (live_run.py)", text, count=1)
    path = os.path.join(out_dir, "porter.toml")
    with open(path, "w") as f:
        f.write(text)
    return path


def tail(path, n=15):
    try:
        return "".join(open(path).readlines()[-n:])
    except OSError as e:
        return f"({e})"


def run(exe, config_path, out_dir, during=None):
    """The run described above; returns the paths it wrote: config, candump, mcap, record_log,
    up_dir. Fails (exit 1) when a process of it does."""
    os.makedirs(out_dir, exist_ok=True)
    bin_dir = os.path.dirname(os.path.abspath(exe))
    p = {
        "config": guest_config(config_path, out_dir),
        "candump": os.path.join(out_dir, "candump.log"),
        "mcap": os.path.join(out_dir, MCAP),
        "record_log": os.path.join(out_dir, "record.log"),
        "up_log": os.path.join(out_dir, "up.log"),
        "scenario_log": os.path.join(out_dir, "scenario.log"),
        "up_dir": os.path.join(out_dir, "up"),
    }
    env = dict(scratch_env(), PORTER_CONFIG=p["config"])
    started = []  # (name, Popen), stopped in reverse order if the run fails

    def start(name, argv, out, **kw):
        proc = subprocess.Popen(argv, stdout=out, stdin=subprocess.DEVNULL, env=env, **kw)
        started.append((name, proc))
        return proc

    def stop(name, proc):
        """SIGTERM, then the exit code (None: it needed SIGKILL after STOP_S)."""
        proc.send_signal(signal.SIGTERM)
        try:
            return proc.wait(timeout=STOP_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            return None

    files = []
    try:
        for k in ("candump", "record_log", "up_log", "scenario_log"):
            files.append(open(p[k], "w"))
        dump_out, rec_log, up_log, sc_log = files
        if during:
            # The hook first: see 1. above.
            ready_r, ready_w = os.pipe()
            env["LIVE_RUN_READY_FD"] = str(ready_w)
            hook = start(" ".join(during), during, None, pass_fds=(ready_w,))
            os.close(ready_w)
            del env["LIVE_RUN_READY_FD"]
            with os.fdopen(ready_r) as ready:
                r, _, _ = select.select([ready], [], [], START_S)
                if not r or not ready.readline():
                    fail(f"{' '.join(during)}: not ready for the stack after {START_S} s "
                         f"(exit {hook.poll()}; its lines above)")
        else:
            hook = None
        # -d: candump reports the frames its socket dropped (a DROPCOUNT line). -r: a receive
        # buffer for the whole run: measured in the guest with the default one, candump (not
        # real-time) dropped 2237 of ~24000 frames while the stack's SCHED_FIFO processes ran.
        # -T: it lags behind the bus, so it is not stopped but left to drain its buffer and end
        # after QUIET_MS of silence once the stack has stopped (a SIGINT cut off the last frames).
        dump = start("candump", ["candump", "-L", "-d", "-r", str(RCVBUF_BYTES), "-T", str(QUIET_MS), IFACE],
                     dump_out, stderr=subprocess.PIPE, text=True)
        rec = start("porter-record", [os.path.join(bin_dir, "porter-record"), "record", p["mcap"],
                                      "--quiet", "--config", p["config"]], rec_log, stderr=subprocess.STDOUT)
        t0 = time.monotonic()
        while not re.search(r"INFO porter_record::capture: recording ", open(p["record_log"]).read()):
            if rec.poll() is not None or time.monotonic() - t0 > START_S:
                fail(f"porter-record did not start recording (exit {rec.poll()}):\n{tail(p['record_log'])}")
            time.sleep(0.05)
        up = start("porter-sim up", [exe, "--config", p["config"], "up", "--iface", IFACE, "--out", p["up_dir"]],
                   up_log, stderr=subprocess.STDOUT)
        scenario = start("porter-sim scenario", [exe, "--config", p["config"], "scenario", "stand",
                                                 "--out", p["up_dir"]], sc_log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + RUN_S
        for name, proc in ((n, q) for n, q in started if q in (scenario, hook)):
            try:
                proc.wait(timeout=max(1.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                fail(f"{name} still running after {RUN_S} s")
        # The scenario's outcome first: a stack that never got ready explains the rest.
        if scenario.returncode != 0:
            fail(f"porter-sim scenario stand: exit {scenario.returncode}\n{tail(p['scenario_log'])}")
        rec_rc = stop("porter-record", rec)
        up_rc = stop("porter-sim up", up)
        try:
            _, dump_err = dump.communicate(timeout=QUIET_MS / 1000 + STOP_S)
        except subprocess.TimeoutExpired:
            fail(f"candump did not end {QUIET_MS} ms after the bus went quiet")
        started.clear()
        if hook is not None and hook.returncode != 0:
            fail(f"{' '.join(during)}: exit {hook.returncode} (its lines above); the stack stopped "
                 f"with exit {up_rc}")
        if rec_rc != 0:
            fail(f"porter-record on SIGTERM: exit {rec_rc}\n{tail(p['record_log'])}")
        if up_rc != 0:
            fail(f"porter-sim up on SIGTERM: exit {up_rc}\n{tail(p['up_log'])}")
        if dump.returncode != 0:
            fail(f"candump exit {dump.returncode}: {dump_err}")
    finally:
        for name, proc in reversed(started):
            if proc.poll() is None:
                print(f"live-run: stopping {name} (pid {proc.pid}): exit {stop(name, proc)}", flush=True)
        for f in files:
            f.close()
    ok(f"porter-sim up on {IFACE} and porter-sim scenario stand, recorded by candump -L and "
       f"porter-record{', the check against it passed' if during else ''}: {out_dir}")
    return p


if __name__ == "__main__":
    argv = sys.argv[1:]
    during = None
    if "--" in argv:
        i = argv.index("--")
        argv, during = argv[:i], argv[i + 1:] or None
    if len(argv) not in (2, 3):
        print(__doc__, file=sys.stderr)
        sys.exit(2)
    run(argv[0], argv[2] if len(argv) > 2 else os.path.join(ROOT, "config/porter.toml"), argv[1], during)
