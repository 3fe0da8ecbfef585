"""What the recorder says about how far it fell behind (soul_ao.nodes.recorder.TopicStats.lag_warning):
a lag is measured in messages against the depth that bridges it (the writers' history for a late
receipt, the recorder's own queue for a late take)."""

from __future__ import annotations

from soul_ao.nodes.recorder import TopicStats


def stats(**kw) -> TopicStats:
    return TopicStats("/soul/slopes", "std_msgs/msg/Float32MultiArray", recorded=10_000, writer_depth=100, **kw)


def test_a_lag_within_half_the_depth_is_not_worth_a_word():
    # 10,000 messages in 10 s = 1000/s: 40 ms of delivery lag held 40 of the writers' 100 messages
    assert stats(delivery_lag_ns=40_000_000, take_lag_ns=2_000_000_000).lag_warning(10.0, qos_depth=10_000) is None


def test_a_delivery_lag_past_half_the_writers_history_is_said_with_its_numbers():
    said = stats(delivery_lag_ns=80_000_000).lag_warning(10.0, qos_depth=10_000)
    assert said is not None and said.startswith("recorder: /soul/slopes: delivery lag up to 80 ms = ~80 messages")
    assert "half of the 100 kept for it" in said and "--rt-priority" in said


def test_a_take_lag_is_measured_against_the_recorders_own_queue():
    said = stats(take_lag_ns=6_000_000_000).lag_warning(10.0, qos_depth=10_000)    # 6 s = 6000 of 10,000
    assert said is not None and "take lag up to 6000 ms = ~6000 messages" in said and "10000 kept" in said
    assert stats(take_lag_ns=6_000_000_000).lag_warning(10.0, qos_depth=20_000) is None
