"""Faults a night at the telescope throws at ``soul-ao up``, with real processes (own ROS domain and
namespace, every process bounded in time and killed at the end):

- ``up`` itself killed with SIGKILL: every node ends with it, the recorder finishes the bag;
- the fault matrix: SIGKILL, and SIGSTOP then SIGCONT, of each loop node in turn, lock-step and
  real time: ``up`` names the node, nothing hangs past a bound, the bag holds every frame up to the
  fault (lock-step: every frame of every topic from 0; real time: every turbulence frame) and its
  report says where each topic ends, as the bag itself does;
- ``up --respawn``: a killed controller starts again, from zero state, and the loop closes again;
  the restart is printed and recorded in the bag;
- a full disk (a 2 MB tmpfs, where this machine lets the test mount one): the recorder stops
  naming the file, the loop runs to its last frame, the bag is readable up to the fault.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip("rclpy")

from soul_ao.nodes.graph import LOOP_NODES  # noqa: E402
from soul_ao.nodes.recorder import REPORT_KEY  # noqa: E402
from bag_validate import assert_doctor_clean  # noqa: E402
from graph_support import NAMESPACE  # noqa: E402
from test_up_cli import env, overrides, soul_ao  # noqa: E402,F401  (env: the module's calibration and domain)

#: What a node of the loop publishes once a frame (the loop topics), by node.
OUTPUTS = {"turbulence_source": "turbulence_modes", "wfs_camera": "slopes", "controller": "modal_command",
           "asm": "actuator_positions"}
LOOP_TOPICS = (*OUTPUTS.values(), "actuator_commands", "residual_modes", "strehl")
#: What the controller publishes, of LOOP_TOPICS.
CONTROLLER_TOPICS = tuple(t for t in LOOP_TOPICS if t in (OUTPUTS["controller"], "actuator_commands"))
#: Real time here: slow enough for two loaded cores (the faults, not the speed, are under test).
REALTIME = ("--pacing", "realtime", "--set", "loop.frame_rate_hz=200")
LOCKSTEP = ("--pacing", "lockstep")
#: Seconds ``up`` may take to leave once a node died (stop the others, the recorder's bag, the report).
LEAVE_BOUND_S = 60


class Up:
    """``soul-ao up ARGS`` running, its stdout and stderr in files (read while it runs)."""

    def __init__(self, env, cwd: Path, *args: str) -> None:
        self.out, self.err = cwd / "up.out", cwd / "up.err"
        with open(self.out, "w") as out, open(self.err, "w") as err:
            self.proc = subprocess.Popen(soul_ao("up", "--namespace", NAMESPACE, "--period", "0.5", *args, *overrides()),
                                         env=env, cwd=cwd, stdout=out, stderr=err, stdin=subprocess.DEVNULL,
                                         start_new_session=True)
        self.cwd = cwd

    def text(self) -> str:
        """up's stdout and stderr, and the last lines of each node's log while up keeps them."""
        err = self.err.read_text()
        logs = re.search(r"^started .*; node logs \(until up ends\) in (\S+)$", err, re.M)
        tails = [f"\n--- {log.name} (last lines):\n" + "\n".join(log.read_text(errors="replace").splitlines()[-80:])
                 for log in sorted(Path(logs.group(1)).glob("*.log"))] if logs else []
        return self.out.read_text() + "\n--- stderr:\n" + err + "".join(tails)

    def wait_for(self, pattern: str, timeout_s: float, stream: str = "out", after: int = 0) -> re.Match:
        """The first match of ``pattern`` (multiline) in ``stream`` past offset ``after``, waiting for it."""
        path = self.out if stream == "out" else self.err
        deadline = time.monotonic() + timeout_s
        while True:
            match = re.compile(pattern, re.M).search(path.read_text(), after)
            if match:
                return match
            if time.monotonic() > deadline or self.proc.poll() is not None:
                raise AssertionError(f"no {pattern!r} in up's {stream} within {timeout_s} s "
                                     f"(rc {self.proc.poll()}):\n{self.text()}")
            time.sleep(0.05)

    def frame(self, timeout_s: float, above: int = -1) -> int:
        """Wait for a status line with a frame above ``above``; return its frame."""
        deadline = time.monotonic() + timeout_s
        while True:
            frames = [int(f) for f in re.findall(r"^frame\s+(\d+)\s+\d+ frames/s", self.out.read_text(), re.M)]
            if frames and frames[-1] > above:
                return frames[-1]
            if time.monotonic() > deadline or self.proc.poll() is not None:
                raise AssertionError(f"no status line past frame {above} within {timeout_s} s:\n{self.text()}")
            time.sleep(0.05)

    def pids(self) -> dict[str, int]:
        started = self.wait_for(r"^started (.*); ", 120, "err").group(1)
        return {m.group(1): int(m.group(2)) for m in re.finditer(r"([\w+]+) \(pid (\d+)\)", started)}

    def leave(self, timeout_s: float = LEAVE_BOUND_S) -> int:
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"up did not leave within {timeout_s} s:\n{self.text()}") from None

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=10)


@contextlib.contextmanager
def running(env, cwd: Path, *args: str) -> Iterator[tuple[Up, dict[str, int]]]:
    """``up ARGS`` and its node pids; everything still running at the end is SIGKILLed."""
    up = Up(env, cwd, *args)
    pids: dict[str, int] = {}
    try:
        pids.update(up.pids())
        yield up, pids
    finally:
        up.kill()
        kill_left(pids.values())


def gone(pid: int) -> bool:
    """True when ``pid`` has ended (a zombie no one reaped yet counts as ended)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return True
    return state in ("Z", "X")


def kill_left(pids) -> None:
    for pid in pids:
        if not gone(pid):
            os.killpg(pid, signal.SIGKILL)


def the_bag(cwd: Path, timeout_s: float = 0.0) -> Path:
    deadline = time.monotonic() + timeout_s
    while True:
        bags = list((cwd / "bags").glob("soul_*"))
        if bags or time.monotonic() >= deadline:
            break
        time.sleep(0.1)
    assert len(bags) == 1, bags
    return bags[0]


def report(bag: Path) -> dict[str, dict]:
    """The recorder's report (metadata.yaml custom_data) by topic name relative to the namespace."""
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    rows = yaml.safe_load(meta["custom_data"][REPORT_KEY])
    return {r["topic"].removeprefix(NAMESPACE + "/"): r for r in rows}


def frames_in_bag(bag: Path, topic: str) -> np.ndarray:
    from soul_ao.bag.reader import read_arrays

    return read_arrays(bag, f"{NAMESPACE}/{topic}").frames


def events_in_bag(bag: Path) -> list[dict]:
    from soul_ao.bag.cdr import decode_message
    from soul_ao.bag.reader import iter_raw

    return [json.loads(decode_message(raw, "std_msgs/msg/String").data)
            for _, _, raw in iter_raw(bag, [f"{NAMESPACE}/loop_events"])]


def assert_bag_holds_every_frame(bag: Path, *, lockstep: bool, killed: Sequence[str] = ()) -> dict[str, dict]:
    """Lock-step: every loop topic from frame 0 without a hole; real time: every turbulence frame from 0
    (the source publishes each frame; the others may skip one whose input came late, and count it
    missed). Always: the report says where each topic starts and ends, as the bag itself does.
    ``killed``: topics of a node SIGKILLed and respawned mid-run, which may lack the few frames it had
    published and the recorder not yet received (a killed writer's messages in flight are gone): at
    most :data:`IN_FLIGHT_FRAMES`, each counted missing in the report."""
    rows = report(bag)
    for topic in LOOP_TOPICS:
        row, frames = rows[topic], frames_in_bag(bag, topic)
        assert (row["first_frame"], row["last_frame"], row["frames"] - row["repeated"]) == \
            (int(frames[0]), int(frames[-1]), len(frames)), (topic, row)         # (a respawned node repeats some)
        if topic in killed:
            holes = int(frames[-1]) + 1 - len(np.unique(frames))
            assert row["first_frame"] == 0 and row["missing"] == holes <= IN_FLIGHT_FRAMES, (topic, row)
        elif lockstep or topic == "turbulence_modes":
            assert row["first_frame"] == 0 and row["missing"] == 0, (topic, row)
            assert np.array_equal(frames, np.arange(frames[-1] + 1)), topic
    return rows


#: Frames a SIGKILLed node may have published that its readers had not received (the loop delay + 1).
IN_FLIGHT_FRAMES = 3


# --- the launcher killed ------------------------------------------------------------------------
def test_up_killed_with_sigkill_takes_every_node_with_it_and_the_recorder_finishes_the_bag(env, tmp_path):
    up = Up(env, tmp_path, "--record", *LOCKSTEP)
    pids = up.pids()
    try:
        up.frame(120, above=20)
        os.kill(up.proc.pid, signal.SIGKILL)
        up.proc.wait(timeout=10)
        killed = time.monotonic()
        while any(not gone(p) for p in pids.values()) and time.monotonic() - killed < 20:
            time.sleep(0.05)
        took = time.monotonic() - killed
        assert all(gone(p) for p in pids.values()), (pids, up.text())
    finally:
        kill_left(pids.values())
    assert took < 10, took                       # the recorder records 2 s more, then finishes its bag
    bag = the_bag(tmp_path)
    assert (bag / "metadata.yaml").exists()      # finished: no repair needed
    rows = assert_bag_holds_every_frame(bag, lockstep=True)
    # the WFS published its last, partial telemetry batch, and the recorder took it
    assert rows["strehl"]["frames"] == rows["slopes"]["frames"] == rows["residual_modes"]["frames"], rows
    assert_doctor_clean(bag)


# --- the fault matrix -----------------------------------------------------------------------------
@pytest.mark.parametrize("pacing", ["lockstep", "realtime"])
@pytest.mark.parametrize("node", LOOP_NODES)
def test_a_loop_node_killed_is_named_the_others_stop_and_the_bag_ends_where_it_died(env, tmp_path, node, pacing):
    with running(env, tmp_path, "--record", *(REALTIME if pacing == "realtime" else LOCKSTEP)) as (up, pids):
        up.frame(120, above=20)
        os.kill(pids[node], signal.SIGKILL)
        code = up.leave()
    out = up.text()
    assert code == 1, out
    assert f"soul-ao up: node {node} DIED (exit code -9); last log lines:" in out
    assert re.search(r"^stopped \(a node died\): \d+ frames", out, re.M), out
    assert all(gone(p) for p in pids.values()), out
    rows = assert_bag_holds_every_frame(the_bag(tmp_path), lockstep=pacing == "lockstep")
    # nothing the dead node published after its death: its topic ends no later than the loop's start
    assert rows[OUTPUTS[node]]["last_frame"] <= rows["turbulence_modes"]["last_frame"] + 2, rows


@pytest.mark.parametrize("pacing", ["lockstep", "realtime"])
@pytest.mark.parametrize("node", LOOP_NODES)
def test_a_loop_node_stopped_then_continued_is_named_silent_and_the_loop_resumes(env, tmp_path, node, pacing):
    fqn = f"{NAMESPACE}/{node}"
    with running(env, tmp_path, "--record", *(REALTIME if pacing == "realtime" else LOCKSTEP)) as (up, pids):
        up.frame(120, above=20)
        os.kill(pids[node], signal.SIGSTOP)
        try:
            silent = up.wait_for(rf"^soul-ao up: node {fqn} SILENT for \d+ s: no diagnostics (since frame \d+|since before its first frame|yet)",
                                  30, "err")
        finally:
            os.kill(pids[node], signal.SIGCONT)
        up.wait_for(rf"^soul-ao up: node {fqn} reports again \(frame \d+\)$", 30, "err", after=silent.end())
        resumed = up.frame(30)
        up.frame(60, above=resumed + 20)                # the loop runs on past the stall
        up.proc.send_signal(signal.SIGINT)
        code = up.leave()
    out = up.text()
    assert code == 0, out
    assert "DIED" not in out, out
    assert_bag_holds_every_frame(the_bag(tmp_path), lockstep=pacing == "lockstep")


# --- respawn --------------------------------------------------------------------------------------
#: The respawn tests' loop: lock-step (no frame lost however loaded the machine), paced at 200 Hz so
#: that the controller is killed mid-run however fast the machine (in plain lock-step, CI's quiet
#: machine ran 600 frames before ``up``'s first status line past frame 60, and the kill hit a
#: controller that had finished); the run ends at ``--frames``, with its linger and acknowledgements.
RESPAWN_PACING = ("--pacing", "paced", "--set", "loop.frame_rate_hz=200")
RESPAWN_FRAMES = 1500


def test_respawn_restarts_a_killed_controller_from_zero_state_the_loop_closes_again_and_the_bag_says_so(
        env, tmp_path):
    n_frames = RESPAWN_FRAMES
    with running(env, tmp_path, "--record", "--respawn", "--frames", str(n_frames), *RESPAWN_PACING) as (up, pids):
        up.frame(120, above=60)
        os.kill(pids["controller"], signal.SIGKILL)
        code = up.leave(180)
    out = up.text()
    assert code == 0, out
    assert re.search(r"^soul-ao up: node controller DIED \(killed by signal 9\) with the loop at frame \d+: "
                     r"respawned \(pid \d+, restart 1 of at most 5\)$", out, re.M), out
    assert re.search(rf"^frame\s+\d+\s+{NAMESPACE}/controller: respawned: exit_code = -9; restart = 1", out, re.M), out
    assert f"done: {n_frames} frames" in out
    bag = the_bag(tmp_path)
    rows = assert_bag_holds_every_frame(bag, lockstep=True, killed=CONTROLLER_TOPICS)
    assert all(rows[t]["last_frame"] == n_frames - 1 for t in LOOP_TOPICS if t != "actuator_positions"), rows
    events = [e for e in events_in_bag(bag) if e["node"] == f"{NAMESPACE}/controller"]
    assert [e["event"] for e in events] == ["started", "respawned", "started"], events
    rejoined = events[2]["frame"]
    assert 0 < rejoined <= n_frames - 300, events            # it rejoined where the loop stood, from history
    # from zero state: at the frame it rejoined, the new controller's command is its gain times one
    # measurement of the residual (the mirror still holds the old shape), far below the old one's
    # integrated command for the same frame (both copies are in the bag); then the loop closes again
    from soul_ao.bag.cdr import decode_frames
    from soul_ao.bag.reader import iter_raw, read_arrays

    copies = []
    for _, _, raw in iter_raw(bag, [f"{NAMESPACE}/modal_command"]):
        batch = decode_frames(raw)
        if batch.frame <= rejoined < batch.frame + len(batch.array):
            copies.append(batch.array[rejoined - batch.frame])
    old, new = copies                                           # the old controller's, then the new one's
    assert np.linalg.norm(new) < 0.5 * np.linalg.norm(old), (np.linalg.norm(new), np.linalg.norm(old))
    strehl = read_arrays(bag, f"{NAMESPACE}/strehl")
    assert strehl.data[-50:, 0].mean() > 0.3, strehl.data[-50:, 0]


def test_a_respawned_controller_holds_its_first_frame_until_the_recorder_reads_it(env, tmp_path):
    """The recorder stopped (SIGSTOP) while the killed controller is respawned cannot match the new
    controller's writers: the new controller holds its first frame until it does
    (``wait_for_recorder``), the lock-step loop waits with it, and once the recorder goes on the bag
    lacks no frame but the few in flight at the kill. (A controller that ran on would take the loop
    through frames the stopped recorder never gets: each writer keeps only its last 100.)"""
    n_frames = RESPAWN_FRAMES
    with running(env, tmp_path, "--record", "--respawn", "--frames", str(n_frames), *RESPAWN_PACING) as (up, pids):
        up.frame(120, above=60)
        os.kill(pids["recorder"], signal.SIGSTOP)
        try:
            os.kill(pids["controller"], signal.SIGKILL)
            up.wait_for(r"^soul-ao up: node controller DIED .* respawned", 60, "err")
            held = up.wait_for(r"^frame\s+\d+.*controller: respawned", 60).end()
            time.sleep(8.0)         # the new controller started meanwhile (a few s), and is held
            # lock-step and held: the loop stands where the kill left it (no status line past it)
            stood = [int(f) for f in re.findall(r"^frame\s+(\d+)\s+\d+ frames/s", up.out.read_text()[held:], re.M)]
        finally:
            os.kill(pids["recorder"], signal.SIGCONT)
        code = up.leave(180)
    out = up.text()
    assert code == 0, out
    assert f"done: {n_frames} frames" in out
    bag = the_bag(tmp_path)
    rows = assert_bag_holds_every_frame(bag, lockstep=True, killed=CONTROLLER_TOPICS)
    assert all(rows[t]["last_frame"] == n_frames - 1 for t in LOOP_TOPICS if t != "actuator_positions"), rows
    assert stood and max(stood) - min(stood) <= IN_FLIGHT_FRAMES, stood
    assert max(stood) <= n_frames - 300, stood                  # (held mid-run, not at its end)


# --- a full disk ----------------------------------------------------------------------------------
@pytest.fixture
def small_disk(tmp_path):
    """A 2 MB tmpfs at tmp_path/disk (skipped where this machine does not let the test mount one)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(disk)], capture_output=True,
                             text=True, timeout=30)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here (needs root or CAP_SYS_ADMIN): {mounted.stderr.strip()}")
    try:
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], timeout=30, check=False)


def test_a_full_disk_stops_the_recorder_naming_its_file_the_loop_runs_on_and_the_bag_reads_up_to_there(
        env, small_disk, tmp_path):
    from soul_ao.cli import main as cli

    n_frames = 600
    up = Up(env, small_disk, "--record", "--frames", str(n_frames), *LOCKSTEP)
    try:
        code = up.leave(180)
    finally:
        up.kill()
    out = up.text()
    assert code == 1, out
    bag = the_bag(small_disk)
    assert re.search(r"^soul-ao up: recorder DIED \(exit code 2\); the loop goes on without it", out, re.M), out
    # (the file named in full: up gives the recorder the bag's absolute path)
    assert re.search(rf"cannot write to \S*bags/{bag.name}/{bag.name}_0\.mcap: No space left on device", out), out
    assert "SILENT" not in out, out                              # (the loop nodes' finish is no silence)
    assert f"done: {n_frames} frames" in out                     # the loop ran to its end
    assert "the run went on without recorder, which died: exit code 1" in out
    copy = tmp_path / "copy"                                   # repair needs room: on the big disk
    subprocess.run(["cp", "-a", str(bag), str(copy)], check=True, timeout=60)
    assert cli(["bag", "repair", str(copy)]) == 0
    assert_doctor_clean(copy)
    frames = frames_in_bag(copy, "turbulence_modes")
    assert frames[0] == 0 and np.array_equal(frames, np.arange(frames[-1] + 1)), frames
    assert 0 < frames[-1] < n_frames - 1, frames               # some of the run, then the disk was full


# --- teardown -------------------------------------------------------------------------------------
def test_every_process_of_a_finished_graph_exits_0(env, tmp_path):
    """Self-contained: a run whose ROS teardown hung and was cut (exit code 14) counts as finished
    for ``up`` and the other graph tests (its frames were all delivered); here every process, the
    recorder too, must leave on its own with 0. (The hang, 1 in ~200 graphs: exit_codes.TEARDOWN_CUT.)"""
    from soul_ao.nodes.graph import LoopGraph
    from test_nodes_graph import SMALL

    with LoopGraph(overrides=SMALL, namespace=NAMESPACE, domain_id=int(env["ROS_DOMAIN_ID"]), max_frames=60,
                   env={"SOUL_AO_CACHE": env["SOUL_AO_CACHE"]}, with_recorder=True,
                   node_parameters={"recorder": {"output": str(tmp_path / "bag")}}) as graph:
        finished = graph.wait(120, LOOP_NODES)
        codes = graph.stop(timeout_s=30)            # the recorder: SIGINT, then it finishes its bag
        report = graph.report()
    assert finished, report
    assert codes == {name: 0 for name in (*LOOP_NODES, "recorder")}, report
