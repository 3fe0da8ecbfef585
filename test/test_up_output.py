"""What ``soul-ao up`` prints, as logic fed with data: events, the real-time judgement, the summary,
the calibration report (no ROS processes here; test_up_cli runs the real thing)."""

from __future__ import annotations

import io

import numpy as np
import pytest

from soul_ao.commands.up_output import (RealTimeWatch, WaitingLine, calibration_report, format_event,
                                        summary_lines)


def test_every_event_prints_node_frame_and_what_changed():
    line = format_event({"node": "/soul/controller", "event": "parameters", "frame": 1054, "stamp_ns": 1,
                         "changes": {"gain_scale": 0.5, "gain": [0.3] * 600}})
    assert line == "frame    1054  /soul/controller: parameters took effect: gain_scale = 0.5, gain = [600 values, 0.3]"
    # an event type this code has never seen, with its own fields: printed readably, nothing lost
    line = format_event({"node": "/soul/controller", "event": "loop_opened", "frame": 77, "stamp_ns": 2,
                         "reason": "residual diverged (12.3 um > 5 um)", "flattened": True})
    assert line.startswith("frame      77  /soul/controller: LOOP OPENED: ")
    assert "flattened = True" in line and line.endswith("reason: residual diverged (12.3 um > 5 um)")
    line = format_event({"node": "/soul/asm", "event": "brand_new_thing", "frame": None, "count": [1, 2]})
    assert line == "frame       ?  /soul/asm: brand new thing: count = [1, 2]"


def diag(frames, missed=0, late=0):
    return {"frames": frames, "missed": missed, "late": late, "rate_hz": 0.0}


def feed(watch, seconds, rate, missed_per_s=0.0, late_per_s=0.0, t0=0.0, start=None):
    """Diagnostics of 4 nodes once a second; returns the notes ``watch`` printed."""
    notes = []
    start = start or {"frames": 0, "missed": 0.0, "late": 0.0}
    for i in range(seconds + 1):
        t = t0 + i
        frames = int(start["frames"] + rate * i)
        missed = int(start["missed"] + missed_per_s * i)
        late = int(start["late"] + late_per_s * i)
        d = {n: diag(frames) for n in ("/soul/turbulence_source", "/soul/controller")}
        d["/soul/asm"] = diag(frames - missed, missed=missed)
        d["/soul/wfs_camera"] = diag(frames, late=late)
        note = watch.update(d, t)
        if note:
            notes.append(note)
    return notes


def test_real_time_held_says_nothing():
    watch = RealTimeWatch(1000.0)
    assert feed(watch, 20, rate=1000, missed_per_s=0.5) == []          # 0.05 % < 0.1 %
    assert not watch.overloaded


def test_overload_is_said_in_words_with_the_rate_reached_and_what_to_do():
    watch = RealTimeWatch(1000.0)
    notes = feed(watch, 8, rate=1000, missed_per_s=200, late_per_s=30)   # 800 frames/s done, 23 % bad
    assert len(notes) == 1 and watch.overloaded
    note = notes[0]
    assert "REAL TIME NOT HELD" in note
    # said at the first judgement (1 s of diagnostics), then repeated only every 10 s
    assert "over the last 1 s the loop ran 800 frames/s of the 1000 asked (x0.80" in note
    assert "the slowest node, /soul/asm, processed that many" in note
    assert "/soul/asm missed or was late on 200 of the 1000 frames due (20.0 %)" in note
    assert "Over all nodes: missed 200 = frames that never ran before their deadline" in note
    assert "late 30 = the WFS measured against a mirror shape older than due" in note
    assert "--set loop.frame_rate_hz=640" in note and "--rt-priority 20" in note and "--pacing paced" in note


def test_warning_repeats_while_it_lasts_and_recovery_is_said():
    watch = RealTimeWatch(250.0)
    notes = feed(watch, 25, rate=250, missed_per_s=5)                    # 2 %: warned at once, then every 10 s
    assert len(notes) == 3 and all("REAL TIME NOT HELD" in n for n in notes)
    start = {"frames": 250 * 26, "missed": 5 * 25, "late": 0}
    notes = feed(watch, 10, rate=250, t0=26, start=start)
    assert len(notes) == 1 and notes[0].startswith("real time held again: 250 frames/s of the 250 asked")


def test_a_single_hiccup_is_not_an_overload():
    watch = RealTimeWatch(50.0)
    assert feed(watch, 10, rate=50, missed_per_s=0.15) == []             # 1 missed frame in a window


def test_summary_has_frames_rate_counters_and_events():
    lines = summary_lines(how="stopped by SIGINT", frames=1500, seconds=30.0, rate_asked_hz=100.0, pacing="realtime",
                          last=(0.41, 250.5), band="H",
                          diagnostics={"/soul/asm": {"missed": 3, "late": 0}, "/soul/wfs_camera": {"late": 7}},
                          events=[{"event": "started"}] * 4 + [{"event": "parameters"}])
    assert lines[0] == "stopped by SIGINT: 1500 frames in 30.0 s since start (50 frames/s, x0.50 real time)"
    assert "last residual 250.5 nm, SR(H) 0.410" in lines[1]
    assert "missed 3, late 7 frames (realtime)" in lines[2]
    assert lines[3] == "  events: parameters x1, started x4"


def test_waiting_line_is_said_once_when_not_a_terminal():
    out = io.StringIO()
    w = WaitingLine(out)
    for _ in range(12):
        w.tick()
        w.interrupt()
    w.end()
    assert out.getvalue() == "waiting for the first frame...\n"


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_waiting_line_updates_in_place_on_a_terminal():
    out = _Tty()
    w = WaitingLine(out)
    for _ in range(3):
        w.tick()
    w.interrupt()                 # event lines come: the waiting line goes on below them
    w.tick()
    w.end()
    text = out.getvalue()
    assert text.count("\rwaiting for the first frame...") == 4 and text.count("\n") == 2


SMALL = ["wfs.n_subapertures=10", "wfs.pupil_separation_subap=12", "wfs.detector_pixels=30",
         "modes.n_modes=40", "controller.n_controlled=30"]


def test_calibration_report_shows_progress_then_says_the_cache_is_used(tmp_path, monkeypatch):
    from soul_ao.config import load_config
    from soul_ao.system import SoulSystem

    monkeypatch.setenv("SOUL_AO_CACHE", str(tmp_path))
    config = load_config(None, SMALL)
    first = io.StringIO()
    with calibration_report(first) as done:
        built = SoulSystem.build(config)
    text = first.getvalue()
    assert [(d["name"], d["cached"]) for d in done] == [("kl_basis", False), ("interaction", False)]
    assert "kl_basis not in the cache" in text and "interaction matrix, mode 40/40 (100 %)" in text
    second = io.StringIO()
    with calibration_report(second) as done:
        again = SoulSystem.build(config)
    assert [(d["name"], d["cached"]) for d in done] == [("kl_basis", True), ("interaction", True)]
    assert "interaction loaded from the cache" in second.getvalue() and "mode" not in second.getvalue()
    np.testing.assert_array_equal(built.wfs.interaction, again.wfs.interaction)
    # the wrappers are gone afterwards
    import soul_ao.system as system
    from soul_ao.physics.calibration import CalibrationCache, interaction_matrix
    assert system.interaction_matrix is interaction_matrix
    assert CalibrationCache.get_or_build.__qualname__ == "CalibrationCache.get_or_build"


def test_counters_of_several_nodes_on_the_same_frames_are_not_counted_twice_and_a_slow_loop_is_said():
    watch = RealTimeWatch(1000.0)
    notes = []
    for i in range(4):            # controller and ASM both skip the same 100 frames a second
        d = {n: {"frames": 900 * i, "missed": 100 * i, "late": 0} for n in ("/soul/controller", "/soul/asm")}
        d["/soul/turbulence_source"] = {"frames": 1000 * i, "missed": 0, "late": 0}
        notes += [n for n in [watch.update(d, float(i))] if n]
    assert len(notes) == 1 and "missed or was late on 100 of the 1000 frames due (10.0 %)" in notes[0]
    # no counter moves, but the whole loop runs at 70 % of the rate asked: not real time either
    slow = RealTimeWatch(1000.0)
    said = [n for i in range(4) for n in [slow.update({"/soul/asm": {"frames": 700 * i, "missed": 0, "late": 0}},
                                                      float(i))] if n]
    assert len(said) == 1 and "the loop ran 700 frames/s of the 1000 asked (x0.70" in said[0]
    lockstep = RealTimeWatch(1000.0, check_rate=False)      # lock-step: as fast as it can, no rate asked
    assert not any(lockstep.update({"/soul/asm": {"frames": 700 * i}}, float(i)) for i in range(4))


def test_the_start_up_second_is_not_judged():
    watch = RealTimeWatch(100.0)
    # first diagnostics: the node started 0.4 s into its 1 s period (40 frames, "40 Hz"), then 100 Hz
    seq = [{"frames": 0, "rate_hz": 0.0}, {"frames": 40, "rate_hz": 40.0}, {"frames": 140, "rate_hz": 100.0},
           {"frames": 240, "rate_hz": 100.0}, {"frames": 340, "rate_hz": 100.0}]
    assert not any(watch.update({"/soul/asm": {**d, "missed": 0, "late": 0}}, float(i)) for i, d in enumerate(seq))


def test_the_rate_reached_is_the_nodes_own_figure_when_they_report_it():
    watch = RealTimeWatch(250.0)
    said = []
    for i in range(6):            # stale frame counters (a node's diagnostics 1 s old) but its own rate: 249.5 Hz
        frames = 250 * max(i - (i % 2), 0)
        d = {"/soul/asm": {"frames": frames, "missed": 0, "late": 0, "rate_hz": 249.5},
             "/soul/controller": {"frames": 250 * i, "missed": 0, "late": 0, "rate_hz": 250.1}}
        said.append(watch.update(d, float(i)))
    assert not any(said)
    j = watch.judge(5.0)
    assert j["rate_hz"] == pytest.approx(249.5) and j["slowest"] == "/soul/asm"


def test_counters_that_keep_climbing_below_the_threshold_are_said_every_repeat():
    """Two nodes that each lose a frame every 5 s: no node's window is overloaded (0.08 %), but over
    all nodes 0.16 % of the frames are lost, and a user watching the counters climb is told."""
    watch = RealTimeWatch(250.0)
    notes = [n for i in range(32) for n in [watch.update(
        {"/soul/wfs_camera": {"frames": 250 * i, "missed": 0, "late": i // 5, "rate_hz": 250.0},
         "/soul/controller": {"frames": 250 * i, "missed": (i + 2) // 5, "late": 0, "rate_hz": 250.0}}, float(i))] if n]
    assert len(notes) == 2 and all(n.startswith("real time slipped: 4 frames missed, late or behind (all nodes)")
                                   for n in notes), notes
    assert not watch.overloaded


def test_paced_overload_says_the_loop_slowed_down_and_the_frames_are_the_same():
    watch = RealTimeWatch(500.0, pacing="paced")
    notes = [n for i in range(6) for n in [watch.update(
        {"/soul/turbulence_source": {"frames": 300 * i, "missed": 0, "late": 0, "behind": 290 * i}}, float(i))] if n]
    assert len(notes) == 1 and notes[0].startswith("RATE NOT HELD: over the last")
    assert "ran 300 frames/s of the 500 asked (x0.60" in notes[0] and "the frames are the same" in notes[0]
    # paced and at its rate, a few frames released late (a stall) is no overload
    held = RealTimeWatch(500.0, pacing="paced")
    assert not any(held.update({"/soul/turbulence_source": {"frames": 500 * i, "missed": 0, "late": 0, "behind": i}},
                               float(i)) for i in range(6))
