"""The entry points' signal policy: SIGTERM and Ctrl-C are acted on at stop points, not inside library calls."""

from __future__ import annotations

import os
import signal

import pytest

from scarlib.runtime import process


@pytest.fixture
def policy():
    saved = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    for s in saved:
        signal.signal(s, signal.SIG_DFL if s == signal.SIGTERM else signal.default_int_handler)
    process.terminate_as_interrupt()
    yield
    process._REQUESTED.clear()
    for s, handler in saved.items():
        signal.signal(s, handler)


def test_sigterm_waits_for_the_next_stop_point(policy):
    os.kill(os.getpid(), signal.SIGTERM)  # delivered here: the handler only records it
    assert process._REQUESTED == [signal.SIGTERM]
    with pytest.raises(process.Terminated, match="terminated by SIGTERM") as err:
        process.stop_point()
    assert err.value.exit_code == 143 and isinstance(err.value, KeyboardInterrupt)
    process.stop_point()  # acted on once


def test_ctrl_c_waits_for_a_stop_point_and_a_second_one_interrupts_at_once(policy):
    os.kill(os.getpid(), signal.SIGINT)
    with pytest.raises(KeyboardInterrupt) as err:
        process.stop_point()
    assert not isinstance(err.value, process.Terminated)
    os.kill(os.getpid(), signal.SIGINT)  # pending again
    with pytest.raises(KeyboardInterrupt):
        os.kill(os.getpid(), signal.SIGINT)  # the second while one is pending: raised by the handler at once


def test_an_ignored_signal_stays_ignored():
    saved = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        process.terminate_as_interrupt()
        assert signal.getsignal(signal.SIGTERM) == signal.SIG_IGN
    finally:
        signal.signal(signal.SIGTERM, saved)
        signal.signal(signal.SIGINT, signal.default_int_handler)


def test_a_rollout_stops_between_steps(policy):
    from _cli import tiny_config

    from scarlib.runtime.config import build_env
    from scarlib.runtime.evaluation import RandomPolicy, rollout

    cfg = tiny_config()
    env = build_env(cfg.task, cfg.observation, 2, seed=0)
    calls = []
    base = RandomPolicy(env)

    def policy_that_is_terminated(td):
        calls.append(1)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGTERM)  # arrives while the policy (a library call) runs
        return base(td)

    with pytest.raises(process.Terminated):
        rollout(policy_that_is_terminated, env, steps=10)
    assert len(calls) == 3  # step 3 finished, step 4 never started
