"""The service's time contract (:mod:`fleet.service_time`): one admission rule, the load a reply
carries, the scheduler's budget and attempts, the client's wait, the give-up attachment."""

import pytest

from fleet import service_time as st
from fleet import wire


def test_admits_is_expected_work_within_the_share_of_the_time_left():
    assert st.admits(0.8, 1.0) and not st.admits(0.81, 1.0)
    assert st.admits(0.0, 0.0) and not st.admits(0.001, 0.0)
    assert not st.admits(0.1, -1.0)  # the requester gave up already


def test_a_workers_load_goes_through_a_reply_unchanged():
    load = st.WorkerLoad(wait_narrowed_s=0.12, wait_global_s=0.9, narrowed_s_per_edge=2e-6, global_s_per_edge=3e-4)
    reply = wire.LocalizeReply("ok", "r1", "m", 1, pose=(1.0, 2.0, 0.0), score=0.5, timings_ms=load.timings_ms())
    back = st.WorkerLoad.of_reply(wire.decode_reply(wire.encode_reply(reply)).timings_ms)
    assert all(getattr(back, k) == pytest.approx(getattr(load, k)) for k in load.__dataclass_fields__)
    assert set(load.timings_ms()) == set(st.LOAD_TIMINGS)


def test_a_reply_without_a_whole_or_sane_load_carries_none():
    assert st.WorkerLoad.of_reply({}) is None
    assert st.WorkerLoad.of_reply({"wait_narrowed": 1.0, "wait_global": 2.0}) is None
    assert st.WorkerLoad.of_reply({k: (-5.0 if k == "wait_global" else 1.0) for k in st.LOAD_TIMINGS}) is None


def test_expected_wait_drains_with_age_and_grows_with_what_was_sent_since():
    load = st.WorkerLoad(wait_narrowed_s=0.2, wait_global_s=1.0, narrowed_s_per_edge=1e-5, global_s_per_edge=1e-3)
    none = {"narrowed": 0, "global": 0}
    assert load.expected_s("narrowed", 100, age_s=0.0, edges_since=none) == pytest.approx(0.2 + 100 * 1e-5)
    assert load.expected_s("narrowed", 100, age_s=0.5, edges_since=none) == pytest.approx(100 * 1e-5)
    sent = {"narrowed": 1000, "global": 500}
    # A narrowed request does not wait for the global ones sent since; a global one waits for all.
    assert load.expected_s("narrowed", 0, age_s=0.0, edges_since=sent) == pytest.approx(0.2 + 1000 * 1e-5)
    assert load.expected_s("global", 200, age_s=0.0, edges_since=sent) == pytest.approx(
        1.0 + 1000 * 1e-5 + 500 * 1e-3 + 200 * 1e-3)


def test_the_schedulers_budget_and_its_attempts():
    now = 10**18
    assert st.budget_s(0, now, default_s=2.0, max_s=60.0) == 2.0
    assert st.budget_s(now + 500_000_000, now, default_s=2.0, max_s=60.0) == pytest.approx(0.5)
    assert st.budget_s(now + 10**15, now, default_s=2.0, max_s=60.0) == 60.0  # a skewed clock
    assert st.budget_s(now - 1, now, default_s=2.0, max_s=60.0) <= 0
    assert st.attempt_s(1.0, others=False, cap_s=None) == 1.0
    assert st.attempt_s(1.0, others=True, cap_s=None) == 0.5
    assert st.attempt_s(1.0, others=True, cap_s=0.3) == 0.3
    assert st.attempt_s(-1.0, others=False, cap_s=None) == st.MIN_ATTEMPT_S


def test_the_client_waits_to_the_deadline_and_the_margin():
    now = 10**18
    assert st.listen_s(now + 2 * 10**9, now) == pytest.approx(2.0 + st.REPLY_MARGIN_S)
    assert st.listen_s(now - 10**9, now) == pytest.approx(0.05 + st.REPLY_MARGIN_S)
    assert st.deadline_ns_for(1.5, now) == now + 1_500_000_000


def test_the_give_up_attachment():
    assert st.decode_give_up(st.encode_give_up(123456789)) == 123456789
    for bad in (b"", b"\x00" * 7, st.encode_give_up(0), st.encode_give_up(-5), b"\x00" * 9):
        with pytest.raises(wire.WireError):
            st.decode_give_up(bad)
