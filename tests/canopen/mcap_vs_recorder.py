#!/usr/bin/env python3
"""A live run's MCAP recording (porter-record) opened with readers that share no code with
porter: the Python `mcap` package (Foxglove's reader) and `jsonschema`.

    tests/canopen/mcap_vs_recorder.py PORTER_BIN_DIR FILE.mcap RECORDER_LOG

RECORDER_LOG is what `porter-record record FILE.mcap` printed on stderr (its totals at the end;
tests/canopen/live_run.py keeps it as OUT_DIR/record.log). It checks:

  - the file reads record by record to its end (magic, every record, the CRCs of every chunk
    and of the data section), and by its summary's chunk indexes to the same messages;
  - the channels are exactly porter's topics (the registry of crates/porter-topics, printed by
    `porter-topics-peer topics`), one each, message encoding `json`, each with its schema named
    by the registry's payload type, encoding `jsonschema`, whose data parses as JSON and is a
    valid JSON Schema of the draft its `$schema` names;
  - every message decodes as JSON that the schema of its channel validates;
  - the messages per channel and in all, counted here, equal what the recorder reports: its
    totals on stderr, the `porter.recording.summary` metadata it writes, and the MCAP
    Statistics record (the mcap writer's own count); every periodic topic has messages.

Prints `mcap-check: ok: ...` per check, `mcap-check: FAIL: ...` and exits 1 on the first that
fails.
"""

import json
import os
import re
import sys
from collections import Counter

import jsonschema
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata, Schema, Statistics
from mcap.stream_reader import StreamReader

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from rig import Checks, porter_tables  # noqa: E402

SUMMARY = "porter.recording.summary"
TOTAL = re.compile(r"^porter-record: (.+) \((\w+)\): ([0-9.]+) s, (\d+) messages, .*, missed (\d+)$")
PER_TOPIC = re.compile(r"^porter-record:\s+(\S+)\s+(\d+) messages, missed (\d+)")

CHECK = Checks("mcap-check")
fail, ok = CHECK.fail, CHECK.ok


def recorder_report(log_path):
    """The recorder's totals on stderr: (messages, missed, stop reason, seconds, {topic: messages})."""
    total, per = None, {}
    try:
        lines = open(log_path).read().splitlines()
    except OSError as e:
        fail(f"the recorder's log: {e}")
    for line in lines:
        if m := TOTAL.match(line):
            total = (int(m[4]), int(m[5]), m[2], float(m[3]))
        elif total and (m := PER_TOPIC.match(line)):
            per[m[1]] = int(m[2])
    if total is None:
        fail(f"{log_path}: no `porter-record: FILE (REASON): S s, N messages, ...` line")
    return (*total, per)


def main(bin_dir, path, log_path):
    try:
        topics, _ = porter_tables(bin_dir)
    except RuntimeError as e:
        fail(f"porter's tables: {e}")
    registry = {t["service"]: t for t in topics}

    schemas, channels, stats, metadata = {}, {}, [], {}
    counts = Counter()  # channel id -> messages
    messages = []  # (channel id, data): validated once the schemas are all known
    try:
        with open(path, "rb") as f:
            for r in StreamReader(f, validate_crcs=True).records:
                if isinstance(r, Schema):
                    # Written again in the summary section: the same record.
                    if schemas.setdefault(r.id, r) != r:
                        fail(f"schema {r.id} written twice, differently: {schemas[r.id]} / {r}")
                elif isinstance(r, Channel):
                    if channels.setdefault(r.id, r) != r:
                        fail(f"channel {r.id} written twice, differently: {channels[r.id]} / {r}")
                elif isinstance(r, Message):
                    counts[r.channel_id] += 1
                    messages.append((r.channel_id, r.data))
                elif isinstance(r, Statistics):
                    stats.append(r)
                elif isinstance(r, Metadata):
                    metadata[r.name] = r.metadata
    except Exception as e:  # the reader raises several types for a corrupt file
        fail(f"{path}: read record by record: {type(e).__name__}: {e}")
    with open(path, "rb") as f:
        try:
            indexed = Counter(ch.id for _, ch, _ in make_reader(f, validate_crcs=True).iter_messages())
        except Exception as e:
            fail(f"{path}: read by its chunk indexes: {type(e).__name__}: {e}")
    if indexed != counts:
        fail(f"{path}: by its chunk indexes {dict(indexed)} messages per channel id, record by record {dict(counts)}")
    ok(f"{path}: {sum(counts.values())} messages read record by record with every CRC checked, "
       "and the same by the summary's chunk indexes")

    by_topic = {c.topic: c for c in channels.values()}
    if len(by_topic) != len(channels) or set(by_topic) != set(registry):
        fail(f"channels {sorted(c.topic for c in channels.values())}, porter's registry {sorted(registry)}")
    validators = {}
    for c in channels.values():
        s = schemas.get(c.schema_id)
        want = registry[c.topic]["payload type"]
        if c.message_encoding != "json" or s is None or s.encoding != "jsonschema" or s.name != want:
            fail(f"channel {c.topic}: message encoding {c.message_encoding!r}, schema "
                 f"{None if s is None else (s.name, s.encoding)}; want json, ({want!r}, 'jsonschema')")
        try:
            doc = json.loads(s.data)
        except ValueError as e:
            fail(f"schema {s.name}: not JSON: {e}")
        # docs/recording.md: draft-07, named by the schema's $schema.
        cls = jsonschema.validators.validator_for(doc, default=None)
        if cls is not jsonschema.Draft7Validator:
            fail(f"schema {s.name}: its $schema {doc.get('$schema')!r} is not draft-07 ({cls})")
        try:
            cls.check_schema(doc)
        except jsonschema.SchemaError as e:
            fail(f"schema {s.name}: not a valid {cls.__name__} schema: {e.message} at {list(e.path)}")
        validators[c.id] = cls(doc)
    ok(f"{len(channels)} channels, exactly porter's registry, each json with its schema named by the "
       "payload type, encoding jsonschema, a valid JSON Schema (draft-07)")

    bad = []
    for n, (cid, data) in enumerate(messages):
        try:
            err = next(validators[cid].iter_errors(json.loads(data)), None)
        except ValueError as e:
            err = e
        if err is not None:
            bad.append((n, channels[cid].topic, str(getattr(err, "message", err))))
    if bad:
        fail(f"{len(bad)} of {len(messages)} messages do not decode as JSON valid against their "
             f"channel's schema; first {bad[0]}")
    total = sum(counts.values())
    # In registry order.
    per = {t: counts[by_topic[t].id] for t in registry}
    ok(f"{len(channels)} channels, {total} messages, 0 undecodable or invalid against their schema")

    # What the recorder reports, three ways: its stderr, its summary metadata, the mcap writer's
    # Statistics record.
    rec_total, rec_missed, reason, secs, rec_per = recorder_report(log_path)
    if (rec_total, rec_per) != (total, per):
        fail(f"the recorder's report ({log_path}): {rec_total} messages {rec_per}; in the file: "
             f"{total} {per}")
    summary = metadata.get(SUMMARY)
    if summary is None:
        fail(f"no {SUMMARY} metadata record")
    meta_per = {t: int(summary.get(f"{t}.messages", -1)) for t in registry}
    if int(summary.get("messages", -1)) != total or meta_per != per:
        fail(f"{SUMMARY}: messages {summary.get('messages')} {meta_per}; in the file: {total} {per}")
    if len(stats) != 1:
        fail(f"{len(stats)} Statistics records, want 1")
    st = stats[0]
    st_per = {channels[cid].topic if cid in channels else cid: n for cid, n in st.channel_message_counts.items()}
    st_per.update({t: 0 for t in registry if t not in st_per})
    if (st.message_count, st_per, st.channel_count, st.schema_count) != (total, per, len(channels), len(schemas)):
        fail(f"Statistics: {st.message_count} messages {dict(st.channel_message_counts)}, "
             f"{st.channel_count} channels, {st.schema_count} schemas; in the file: {total} {per}, "
             f"{len(channels)} channels, {len(schemas)} schemas")
    ok(f"messages per channel and in all ({total}) as the recorder reports them: its stderr "
       f"({reason} after {secs} s, missed {rec_missed}), its {SUMMARY} metadata and the Statistics record")

    empty = sorted(t for t, row in registry.items() if row["rate"] != "on demand" and per[t] == 0)
    if empty:
        fail(f"periodic topics without a message: {empty} (a recording of the live stack?)")
    ok("every periodic topic recorded: " + ", ".join(f"{t} {n}" for t, n in per.items()))
    print("mcap-check: all checks passed", flush=True)


if __name__ == "__main__":
    if len(sys.argv) != 4:
        print(__doc__, file=sys.stderr)
        sys.exit(2)
    main(*sys.argv[1:])
