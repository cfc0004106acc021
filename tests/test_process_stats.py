"""The bench's CPU sampler counts a process's helpers when asked: the CPU time of a child
that ended and was reaped, and of one still running (server/bench/process_stats.py)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

from ahrs_mocap.server.bench.process_stats import ProcessSampler

SPIN_S = 0.3  # CPU seconds each child spends

PARENT = textwrap.dedent(f"""
    import subprocess, sys, time
    assert sys.stdin.readline() == "go\\n"  # the samplers have started
    spin = ("import sys, time\\n"
            "while time.process_time() < {SPIN_S}: pass\\n"
            "print('spun', flush=True)\\n"
            "sys.stdin.read()\\n")
    ended = subprocess.Popen([sys.executable, "-c", spin], stdin=subprocess.DEVNULL,
                             stdout=subprocess.PIPE, text=True)
    running = subprocess.Popen([sys.executable, "-c", spin], stdin=subprocess.PIPE,
                               stdout=subprocess.PIPE, text=True)
    assert ended.stdout.readline() == "spun\\n" and ended.wait() == 0
    assert running.stdout.readline() == "spun\\n"
    print("ready", flush=True)
    sys.stdin.read()
    running.stdin.close()
    running.wait()
""")


def test_children_count_when_asked() -> None:
    parent = subprocess.Popen([sys.executable, "-c", PARENT], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        with_children = ProcessSampler(parent.pid, with_children=True).start()
        alone = ProcessSampler(parent.pid).start()
        assert parent.stdin is not None
        parent.stdin.write("go\n")
        parent.stdin.flush()
        assert parent.stdout is not None and parent.stdout.readline() == "ready\n"
        counted, own = with_children.stop(), alone.stop()
    finally:
        assert parent.stdin is not None
        parent.stdin.close()
        parent.wait(timeout=60)
    cpu_s = counted.cpu_percent / 100.0 * counted.wall_s
    own_s = own.cpu_percent / 100.0 * own.wall_s
    # both children's spins (their interpreters' start-up on top), the parent's own less
    assert cpu_s >= 2 * SPIN_S * 0.95, (cpu_s, own_s)
    assert own_s < SPIN_S, (cpu_s, own_s)
