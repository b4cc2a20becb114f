"""What tests/canopen's checks run porter with. Standard library only (smoke.py runs on Debian's
python3 without the venv).

- ideal_sensor_config(): the shipped file with the simulated sensors' noise and biases of
  `[plant.sensors]` set to 0, so that what a TPDO carries is exactly what the drive applies or
  the plant does (a torque actual equal to the command to the LSB, the IMU's z acceleration g),
  for the protocol checks; candump_vs_dbc.py checks the noise itself, on the shipped file.
- Checks(prefix): the `PREFIX: ok: ...` / `PREFIX: FAIL: ...` lines every script prints, a
  failure ending the script with exit 1 and the output of the simulator it watches (`.sim`).
- config_with(overrides, src): `src` with keys of its sections set (or added), e.g.
  {"can": {"control_rate_hz": "50.0"}}: the values as TOML text.
- scratch_env(): the environment with an iceoryx2 root of its own (`PORTER_IOX2_ROOT`), so
  that a simulator killed by a failing check leaves nothing under the default root that a
  later run (`porter-sim up` checks that it leaves none) would find.
- porter_tables(bin_dir): porter's topic registry and process table (crates/porter-topics) as
  porter prints them (`porter-topics-peer topics` / `processes`, the tables of docs/topics.md),
  for the checks that compare what another tool sees with them; topic_rate_hz() a topic's
  nominal rate at a configuration."""

import atexit
import os
import re
import shutil
import subprocess
import sys
import tempfile

SHIPPED = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../config/porter.toml"))


def _section(text, name, src):
    """The match of section [name] of a config's text: group 1 its body, up to the next header."""
    m = re.search(rf"^\[{re.escape(name)}\][^\n]*\n(.*?)(?=^\[|\Z)", text, re.M | re.S)
    if m is None:
        raise ValueError(f"{src}: no [{name}] section")
    return m


def _temp_config(text, prefix):
    """Writes `text` into a temporary .toml file (removed at exit) and returns its path."""
    fd, path = tempfile.mkstemp(prefix=prefix, suffix=".toml")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    atexit.register(os.remove, path)
    return path


def ideal_sensor_config(src=SHIPPED):
    """Writes `src` with every `*_noise` and `*_bias` key of [plant.sensors] set to 0 into a
    temporary file (removed at exit) and returns its path; raises ValueError when the section
    has none."""
    text = open(src).read()
    m = _section(text, "plant.sensors", src)
    section, n = m[1], 0

    def zero(line):
        nonlocal n
        k = re.match(r"^(\w+_(noise|bias))\s*=\s*(\[[^\]]*\]|[^#\s]+)", line)
        if k is None:
            return line
        n += 1
        value = "[0.0, 0.0, 0.0]" if k[3].startswith("[") else "0.0"
        return f"{k[1]} = {value}  # ideal sensors (tests/canopen/rig.py)"

    section = "\n".join(zero(line) for line in section.split("\n"))
    if n == 0:
        raise ValueError(f"{src}: no *_noise or *_bias key in [plant.sensors]")
    return _temp_config(text[: m.start(1)] + section + text[m.end(1):], "porter-ideal-sensors-")


def config_with(overrides, src=SHIPPED):
    """Writes `src` with the given keys of its sections set to the given TOML values (a key the
    section lacks is added at its end) into a temporary file (removed at exit); returns its
    path. Raises ValueError for a section `src` does not have."""
    text = open(src).read()
    for name, keys in overrides.items():
        m = _section(text, name, src)
        body = m[1]
        for key, value in keys.items():
            line = f"{key} = {value}  # tests/canopen (rig.config_with)"
            body, n = re.subn(rf"^{re.escape(key)}\s*=.*$", line, body, count=1, flags=re.M)
            if n == 0:
                body = body.rstrip("\n") + "\n" + line + "\n\n"
        text = text[: m.start(1)] + body + text[m.end(1):]
    return _temp_config(text, "porter-canopen-")


def scratch_env():
    """os.environ with PORTER_IOX2_ROOT a fresh temporary directory (removed at exit)."""
    # Short: the root plus its event sockets' names must fit a unix socket path (44 bytes).
    root = tempfile.mkdtemp(prefix="iox2-")
    atexit.register(shutil.rmtree, root, True)
    return dict(os.environ, PORTER_IOX2_ROOT=root + "/")


def md_rows(text):
    """The rows of the first markdown table in `text` as dicts keyed by its header, the cells
    without backticks; raises ValueError when there is none."""
    lines = [line.strip() for line in text.splitlines() if line.strip().startswith("|")]
    if len(lines) < 3:
        raise ValueError(f"no markdown table in {text!r}")

    def cells(line):
        return [c.strip().replace("`", "") for c in line.strip("|").split("|")]

    head = cells(lines[0])
    return [dict(zip(head, cells(line))) for line in lines[2:]]


def porter_tables(bin_dir):
    """(topics, processes): porter's registry and process table as row dicts, printed by
    `BIN_DIR/porter-topics-peer` from porter_topics::TOPICS and PROCESSES (keys: "service",
    "payload type", "rate", "publisher", ...; "process", "program", ...). Raises RuntimeError
    naming the command when it fails."""
    def table(what):
        argv = [os.path.join(bin_dir, "porter-topics-peer"), what]
        try:
            out = subprocess.run(argv, capture_output=True, text=True, timeout=60)
            if out.returncode != 0:
                raise RuntimeError(f"exit {out.returncode}: {out.stderr.strip()}")
            return md_rows(out.stdout)
        except (OSError, subprocess.TimeoutExpired, RuntimeError, ValueError) as e:
            raise RuntimeError(f"`{' '.join(argv)}`: {e}") from e

    return table("topics"), table("processes")


def topic_rate_hz(row, cfg):
    """A registry row's nominal rate [Hz] at the configuration `cfg` (parsed TOML): "control"
    follows can.control_rate_hz, "N Hz" is fixed; None for "on demand" and for "1/Ts" (the MPC
    preset's, not resolved here)."""
    rate = row["rate"]
    if rate.startswith("control"):
        return float(cfg["can"]["control_rate_hz"])
    m = re.fullmatch(r"([0-9.]+) Hz", rate)
    return float(m[1]) if m else None


class Checks:
    """One line per check, `PREFIX: ok: ...`; the first failure prints `PREFIX: FAIL: ...`, the
    output of the simulator in `.sim` (a Popen with text pipes, killed if still running), and
    exits 1."""

    def __init__(self, prefix):
        self.prefix = prefix
        self.sim = None

    def ok(self, msg):
        print(f"{self.prefix}: ok: {msg}", flush=True)

    def fail(self, msg):
        print(f"{self.prefix}: FAIL: {msg}", flush=True)
        if self.sim is not None:
            if self.sim.poll() is None:
                self.sim.kill()
            out, err = self.sim.communicate()
            print(f"simulator exit {self.sim.returncode}\nstdout:\n{out}\nstderr:\n{err}", flush=True)
        sys.exit(1)
