"""skipvla_ros.core.sync: approximate-time pairing of streams."""

import pytest

from skipvla_ros.core.sync import ApproximateSync, OutOfOrder


def stamps(result):
    return {k: s for k, (s, _) in result.items()}


def test_pairs_within_skew_in_any_arrival_order():
    sync = ApproximateSync(["rgb", "depth", "wrist"], max_skew=0.01)
    assert sync.add("rgb", 1.000, "a") is None
    assert sync.add("wrist", 1.004, "c") is None
    out = sync.add("depth", 0.998, "b")
    assert stamps(out) == {"rgb": 1.000, "depth": 0.998, "wrist": 1.004}
    assert out["rgb"][1] == "a"
    # The next frame arrives depth first.
    assert sync.add("depth", 1.100, "b2") is None
    assert sync.add("rgb", 1.101, "a2") is None
    assert stamps(sync.add("wrist", 1.099, "c2")) == {"rgb": 1.101, "depth": 1.100, "wrist": 1.099}


def test_skew_too_large_waits_for_a_better_match():
    sync = ApproximateSync(["rgb", "depth"], max_skew=0.005)
    assert sync.add("rgb", 1.00, 0) is None
    assert sync.add("depth", 1.02, 0) is None           # 20 ms apart: no set
    assert stamps(sync.add("rgb", 1.021, 1)) == {"rgb": 1.021, "depth": 1.02}


def test_each_message_is_used_once_and_a_dropped_stream_does_not_block():
    sync = ApproximateSync(["rgb", "depth"], max_skew=0.005)
    sync.add("rgb", 1.0, 0)
    assert sync.add("depth", 1.0, 0) is not None
    assert sync.add("depth", 1.1, 1) is None             # rgb frame 1.1 lost
    assert sync.add("depth", 1.2, 2) is None
    assert stamps(sync.add("rgb", 1.2, 2)) == {"rgb": 1.2, "depth": 1.2}
    assert all(len(q) == 0 for q in sync.queues.values())


def test_out_of_order_is_rejected_with_a_reason():
    sync = ApproximateSync(["rgb", "depth"], max_skew=0.005)
    sync.add("rgb", 2.0, 0)
    with pytest.raises(OutOfOrder, match="not after the previous"):
        sync.add("rgb", 1.9, 0)
    with pytest.raises(OutOfOrder, match="not after the previous"):
        sync.add("rgb", 2.0, 0)                           # a duplicate
    with pytest.raises(OutOfOrder, match="not a time"):
        sync.add("rgb", float("nan"), 0)                  # would pass the order check and switch it off
    with pytest.raises(OutOfOrder, match="not after the previous"):
        sync.add("rgb", 1.95, 0)                          # it still holds after the NaN
    assert sync.add("depth", 2.0, 0) is not None
    with pytest.raises(OutOfOrder):
        sync.add("depth", 1.5, 0)
    sync.reset()
    assert sync.add("rgb", 1.0, 0) is None                # after a reset (clock jumped back), accepted


def test_queue_is_bounded_and_bad_arguments():
    sync = ApproximateSync(["a", "b"], max_skew=0.001, queue_size=3)
    for k in range(10):
        sync.add("a", float(k), k)
    assert len(sync.queues["a"]) == 3
    with pytest.raises(KeyError):
        sync.add("c", 1.0, 0)
    with pytest.raises(ValueError):
        ApproximateSync(["a", "a"], 0.01)
    with pytest.raises(ValueError):
        ApproximateSync(["a"], -1.0)
