"""common.fabric.latest: the newest sample on a key, decoded when asked, over a real router."""

from __future__ import annotations

from common.fabric.latest import Latest
from common.fabric.messages import JointState
from tests.conftest import wait_for

KEY = "moirs/latest-test/bus/joint_states"


def _state(stamp_ns: int, q: float) -> bytes:
    return JointState(stamp_ns, ("joint_1",), (q,), (0.0,), (0.0,)).to_json()


def test_latest_keeps_the_newest_good_sample_and_skips_bad_ones(zenoh_session) -> None:
    listener, talker = zenoh_session(), zenoh_session()
    latest = Latest(listener, KEY, JointState)
    assert latest.get() is None  # nothing put yet
    # readiness: put until the subscriber has it (the declaration travels through the router)
    wait_for(lambda: talker.put(KEY, _state(1, 0.1)) or latest.get() is not None, 10.0, "one")
    first = latest.get()
    assert first is not None and first.position == (0.1,)
    for k in range(2, 50):  # a burst: only the newest is kept, the rest never reach Python
        talker.put(KEY, _state(k, 0.01 * k))
    wait_for(lambda: (s := latest.get()) is not None and s.stamp_ns == 49, 10.0, "the newest")
    talker.put(KEY, b'{"stamp_ns": "soon"}')  # malformed: counted, the last good one stays
    wait_for(lambda: latest.get() is not None and latest.rejected == 1, 10.0, "the rejection")
    kept = latest.get()
    assert kept is not None and kept.stamp_ns == 49 and kept.position == (0.49,)
    talker.delete(KEY)  # a delete is not a state: ignored
    talker.put(KEY, _state(50, 0.5))
    wait_for(lambda: (s := latest.get()) is not None and s.stamp_ns == 50, 10.0, "after a bad one")
    assert latest.rejected == 1
    latest.undeclare()
