"""Catch the rare hung ROS teardown, or stuck start, of a node process with a native stack.

Runs short lock-step graphs (the graph tests' small system) one after another, for ``--minutes``.
Each node process arms its teardown cut after logging "run complete ... leaving ROS" (the line
before its ROS teardown): 3 s later it writes its own Python tracebacks (faulthandler), thread
states and native stacks (py-spy, :mod:`soul_ao.nodes.native_stacks`) to its log, 9 s after that
the cut ends it (exit code 14). A node still alive ``--hang-s`` after that line is caught here too:
its thread states again (do the CPU ticks grow: spinning, or waiting?) and ``gdb``'s ``thread apply
all bt`` go to ``--out``/stacks-PID.txt, and the graph's logs are kept. A node stuck short of its
first executor turn ends itself with its stacks in its log (exit 12, ``exit_codes.STUCK_AT_START``)
and the graph starts it once more: that graph's logs are kept too. Prints one line per graph and a
summary: graphs run, node exits by code, teardown times (log line to exit), hangs caught, stuck starts.

Usage: ``python bench/stress_teardown.py --minutes 20 --out /tmp/teardown`` (py-spy: ``pip install
py-spy``, gdb: ``apt-get install gdb``; ptrace must be allowed: root, or ``kernel.yama.ptrace_scope=0``).
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "test"))

from soul_ao.nodes.exit_codes import TEARDOWN_WATCHDOG_S  # noqa: E402
from soul_ao.nodes.native_stacks import THREAD_STATES  # noqa: E402

LEAVING = "run complete: every frame published; leaving ROS"


def native_stacks(pid: int, out: Path) -> None:
    """Thread states and gdb's stacks of ``pid`` into ``out``/stacks-PID.txt (after the node's own dump)."""
    parts = []
    for command in (["bash", "-c", THREAD_STATES.format(pid=pid)],
                    ["gdb", "-p", str(pid), "-batch", "-ex", "thread apply all bt"]):
        try:
            done = subprocess.run(command, capture_output=True, text=True, timeout=60)
            parts.append(f"$ {' '.join(command)}\n{done.stdout}\n{done.stderr}")
        except (OSError, subprocess.TimeoutExpired) as err:
            parts.append(f"$ {' '.join(command)}\nfailed: {err}")
    (out / f"stacks-{pid}.txt").write_text("\n".join(parts))


def main() -> int:
    from graph_support import calibration_cache, domain
    from soul_ao.nodes.graph import LOOP_NODES, LoopGraph
    from test_nodes_graph import SMALL

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=20.0)
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--hang-s", type=float, default=6.0, help="a teardown longer than this is caught here "
                   "(after the node's own dump at 3 s)")
    p.add_argument("--out", default="/tmp/soul_ao_teardown")
    p.add_argument("--nice", type=int, default=0, help="run the nodes at this niceness (19: starved of CPU by "
                   "whatever else runs, as beside another graph's SCHED_FIFO processes)")
    args = p.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    codes: Counter[int] = Counter()
    teardown_s: list[float] = []
    caught: list[str] = []
    stuck_starts: list[str] = []
    graphs = 0
    stop: list[int] = []                # Ctrl-C: finish this graph, then the summary
    signal.signal(signal.SIGINT, lambda signum, _frame: stop.append(signum))
    with tempfile.TemporaryDirectory() as cache, calibration_cache(Path(cache), SMALL) as env:
        end = time.monotonic() + 60 * args.minutes
        while time.monotonic() < end and not stop:
            graphs += 1
            logs = out / f"graph-{graphs}"
            leaving_at: dict[str, float] = {}
            hung: list[str] = []
            exited_at: dict[str, float] = {}
            captures: list[threading.Thread] = []
            with LoopGraph(overrides=SMALL, namespace=f"/stress{os.getpid()}", domain_id=domain(),
                           max_frames=args.frames, env=env, log_dir=logs,
                           launch_prefix={name: ["nice", "-n", str(args.nice)] for name in LOOP_NODES}) as graph:
                deadline = time.monotonic() + 240
                while graph.running() and time.monotonic() < deadline:
                    now = time.monotonic()
                    for node in graph.nodes:
                        if node.name not in leaving_at and LEAVING in graph.log(node.name):
                            leaving_at[node.name] = now
                        if node.name in leaving_at and node.returncode() is None and \
                                now - leaving_at[node.name] > args.hang_s and node.name not in hung:
                            capture = threading.Thread(target=native_stacks, args=(node.pid, out))
                            capture.start()             # (at once: the graph's other nodes may hang too)
                            captures.append(capture)
                            hung.append(node.name)
                            caught.append(f"graph {graphs}: {node.name}")
                            print(f"graph {graphs}: {node.name} (pid {node.pid}) hung in its teardown: stacks in "
                                  f"{out}/stacks-{node.pid}.txt", flush=True)
                        if node.returncode() is not None and node.name not in exited_at:
                            exited_at[node.name] = now
                    time.sleep(0.02)
                for capture in captures:
                    capture.join()
                took = {name: exited_at[name] - leaving_at[name] for name in exited_at if name in leaving_at}
                teardown_s.extend(took.values())
                for name, rc in graph.poll():
                    codes[rc] += 1
            slow = max(took.values(), default=0.0) > TEARDOWN_WATCHDOG_S      # (its log has the node's own dump)
            stuck = [n.name for n in graph.nodes if n.start_retries]            # (its log has the node's own dump)
            stuck_starts.extend(f"graph {graphs}: {name}" for name in stuck)
            if not hung and not slow and not stuck and all(rc == 0 for _, rc in graph.poll()):
                shutil.rmtree(logs, ignore_errors=True)
            print(f"graph {graphs}: exit codes {sorted(rc for _, rc in graph.poll())}, teardown max "
                  f"{max(took.values(), default=0.0):.2f} s" + (f"; stuck at start, started again: {', '.join(stuck)} "
                                                                f"(logs in {logs})" if stuck else ""), flush=True)
    t = sorted(teardown_s)
    print(f"{graphs} graphs, node exits by code {dict(codes)}, hangs caught {len(caught)}, stuck starts "
          f"{len(stuck_starts)} {stuck_starts}; teardown (log line to exit, 20 ms polling): median "
          f"{t[len(t) // 2]:.2f} s, max {t[-1]:.2f} s" if t else f"{graphs} graphs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
