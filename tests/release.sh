# tests/release.sh (sourced): the release artifacts every script of the suite uses, built in
# one cargo invocation shape so that they are built once.
#
# Cargo resolves features per invocation: over the packages it selects, and with the
# dev-dependencies only when a test or bench target is among them. Two invocations that select
# differently rebuild every crate whose features come out different. Measured on a clean clone
# (two cores): after `cargo test --release -p porter-simrobot --test working_set` (194 crates, 176 s),
# the vcan step's `cargo build --release -p porter-canio -p porter-sim ...` rebuilt 140 crates
# (252 s: syn, proc-macro2, bitflags, libc ... with other features, and all that depends on
# them), `-p porter-e2e --no-run` 39 more (130 s), the perf gate's selections 86 more (160 s).
# With the one shape below: 258 crates once (381 s), then nothing. It also makes the binaries
# the vcan suite judged the ones tests/vcan/live runs and packaging/build-deb ships.
#
#   porter_release_build [CARGO-ARGS...]        build them (quick when fresh)
#   porter_release_exes KIND NAME-GLOB [PKG]    the executables of the targets of that kind
#                                               (bin, test, bench) whose name matches

# The integration tests of porter-e2e (the vcan and systemd suites run them from release
# builds), the release-only test of porter-simrobot and the benchmarks of the perf gate.
porter_release_targets() {
    local root f
    root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
    printf '%s\n' --workspace --bins --test working_set
    for f in "$root"/tests/e2e/tests/*.rs; do
        printf '%s\n' --test "$(basename "$f" .rs)"
    done
    printf '%s\n' --bench instructions --bench stack_latency --bench mpc_step
}

porter_release_build() {
    local targets
    mapfile -t targets < <(porter_release_targets)
    cargo build --release --locked "${targets[@]}" "$@"
}

porter_release_exes() {
    local kind=$1 glob=$2 pkg=${3:-}
    porter_release_build --message-format=json 2>/dev/null | python3 -c '
import fnmatch, json, sys
kind, glob, pkg = sys.argv[1:4]
for line in sys.stdin:
    try:
        m = json.loads(line)
    except ValueError:
        continue
    if m.get("reason") != "compiler-artifact" or not m.get("executable"):
        continue
    t = m["target"]
    # package_id: "path+file:///.../porter-e2e#0.1.0" (or "name 0.1.0 (...)" before cargo 1.77)
    if kind in t["kind"] and fnmatch.fnmatch(t["name"], glob) and (not pkg or pkg in m["package_id"]):
        print(m["executable"])
' "$kind" "$glob" "$pkg"
}
