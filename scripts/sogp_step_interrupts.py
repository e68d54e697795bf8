"""Which sparse-GP control-loop steps did the guest kernel interrupt, and what did that cost?

Runs `target/release/examples/sogp_step_spans` (build it first: `cargo build --release
--example sogp_step_spans`) pinned to one CPU under `perf record -k CLOCK_MONOTONIC -a` with
the interrupt-entry tracepoints, then splits the steps into those with an interrupt entry on
that CPU between their start and end and those without, and prints p50/p99/p99.9/max of
each. Needs Linux, perf and the permission to trace (root, or perf_event_paranoid ≤ -1).

  python3 scripts/sogp_step_interrupts.py [--cpu 1]
"""
import argparse
import bisect
import collections
import os
import subprocess
import tempfile

EVENTS = [
    "irq_vectors:local_timer_entry",
    "irq_vectors:call_function_entry",
    "irq_vectors:call_function_single_entry",
    "irq_vectors:reschedule_entry",
    "irq_vectors:irq_work_entry",
    "irq:irq_handler_entry",
]


def pct(sorted_values, q):
    return sorted_values[int((len(sorted_values) - 1) * q)]


def summary(values):
    v = sorted(values)
    if not v:
        return "none"
    return "p50 %.1f µs  p99 %.1f µs  p99.9 %.1f µs  max %.1f µs" % (
        pct(v, 0.5), pct(v, 0.99), pct(v, 0.999), v[-1])


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--cpu", type=int, default=1)
    parser.add_argument("--bin", default="target/release/examples/sogp_step_spans")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        data, spans_path = os.path.join(tmp, "perf.data"), os.path.join(tmp, "spans.txt")
        record = ["perf", "record", "-q", "-k", "CLOCK_MONOTONIC", "-a", "-o", data]
        for e in EVENTS:
            record += ["-e", e]
        record += ["--", "taskset", "-c", str(args.cpu), args.bin]
        with open(spans_path, "w") as out:
            subprocess.run(record, stdout=out, check=True)
        script = subprocess.run(
            ["perf", "script", "-i", data, "-F", "cpu,time,event", "--ns"],
            capture_output=True, text=True, check=True).stdout
        spans = [tuple(map(int, line.split())) for line in open(spans_path)]
    events = []
    for line in script.splitlines():
        f = line.split()
        if len(f) >= 3 and int(f[0].strip("[]")) == args.cpu:
            events.append((round(float(f[1].rstrip(":")) * 1e9), f[2].rstrip(":")))
    events.sort()
    times = [t for t, _ in events]
    seconds = (spans[-1][1] - spans[0][0]) / 1e9
    kinds = collections.Counter(name.split(":")[-1] for _, name in events)
    print("%d steps in %.2f s on CPU %d; interrupts taken there: %s (%.0f per second)" % (
        len(spans), seconds, args.cpu, dict(kinds.most_common()), len(events) / seconds))
    hit, clean = [], []
    for start, end in spans:
        inside = bisect.bisect_right(times, end) > bisect.bisect_left(times, start)
        (hit if inside else clean).append((end - start) / 1e3)
    print("all steps:                    " + summary(hit + clean))
    print("with an interrupt inside (%d, %.2f %%): %s" % (
        len(hit), 100 * len(hit) / len(spans), summary(hit)))
    print("without (%d):               %s" % (len(clean), summary(clean)))


if __name__ == "__main__":
    main()
