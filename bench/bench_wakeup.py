"""How long a process takes to see a reply from another one that computed before answering: the
hop from a worker back to the API process, on this machine, without any of our code.

A child process waits on a Unix socket pair, busy-loops `--busy-ms` when a byte arrives (a
worker's update), stamps the time and answers; the parent reads the answer and prints how long
after the stamp it got it (CLOCK_MONOTONIC is shared by processes). With the parent idle for the
whole computation, its CPU may go to sleep; on a VM, waking a sleeping virtual CPU costs the
hypervisor's scheduling as well. Printed for both processes free, on the same CPU, and on two.

    python bench/bench_wakeup.py [--busy-ms 20] [--n 150]
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import struct
import time

_STAMP = struct.Struct("d")


def measure(parent_cpu: int | None, child_cpu: int | None, busy_s: float, n: int) -> list[float]:
    ours, theirs = socket.socketpair()
    pid = os.fork()
    if pid == 0:  # the child: compute, then answer with the time it answered
        ours.close()
        if child_cpu is not None:
            os.sched_setaffinity(0, {child_cpu})
        while theirs.recv(1):
            t0 = time.perf_counter()
            while time.perf_counter() - t0 < busy_s:
                pass
            theirs.send(_STAMP.pack(time.perf_counter()))
        os._exit(0)
    theirs.close()
    allowed = os.sched_getaffinity(0)
    if parent_cpu is not None:
        os.sched_setaffinity(0, {parent_cpu})
    waits = []
    try:
        for _ in range(n):
            ours.send(b"x")
            answer = ours.recv(_STAMP.size)
            waits.append((time.perf_counter() - _STAMP.unpack(answer)[0]) * 1e6)
    finally:
        ours.close()
        os.waitpid(pid, 0)
        os.sched_setaffinity(0, allowed)
    return waits


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--busy-ms", type=float, default=20.0)
    ap.add_argument("--n", type=int, default=150)
    args = ap.parse_args(argv)
    cpus = sorted(os.sched_getaffinity(0))
    layouts = [("free", None, None), ("same CPU", cpus[0], cpus[0])]
    if len(cpus) > 1:
        layouts.append(("two CPUs", cpus[0], cpus[1]))
    print(f"| layout | reply seen after (us) p50 | p90 |   ({args.busy_ms:g} ms of work, {args.n} replies)")
    print("|---|---|---|")
    for name, parent, child in layouts:
        waits = sorted(measure(parent, child, args.busy_ms / 1000, args.n))
        print(f"| {name} | {statistics.median(waits):.0f} | {waits[int(0.9 * len(waits))]:.0f} |")


if __name__ == "__main__":
    main()
