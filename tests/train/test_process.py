"""The entry points' signal policy: inside the training loop and rollouts SIGTERM and Ctrl-C are acted on at stop
points, not inside library calls; during set-up and shutdown they act at once."""

from __future__ import annotations

import os
import signal

import pytest

from scarlib import process
from scarlib.stopping import Terminated, stop_point, stops_deferred


@pytest.fixture
def policy():
    saved = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    for s in saved:
        signal.signal(s, signal.SIG_DFL if s == signal.SIGTERM else signal.default_int_handler)
    process.terminate_as_interrupt()
    yield
    with stops_deferred():
        try:
            stop_point()  # drops one left pending
        except KeyboardInterrupt:
            pass
    for s, handler in saved.items():
        signal.signal(s, handler)


def test_sigterm_waits_for_the_next_stop_point(policy):
    with stops_deferred():
        os.kill(os.getpid(), signal.SIGTERM)  # delivered here: the handler only records it
        with pytest.raises(Terminated, match="terminated by SIGTERM") as err:
            stop_point()
        assert err.value.exit_code == 143 and isinstance(err.value, KeyboardInterrupt)
        stop_point()  # acted on once


def test_ctrl_c_waits_for_a_stop_point_and_a_second_one_interrupts_at_once(policy):
    with stops_deferred():
        os.kill(os.getpid(), signal.SIGINT)
        with pytest.raises(KeyboardInterrupt) as err:
            stop_point()
        assert not isinstance(err.value, Terminated)
        os.kill(os.getpid(), signal.SIGINT)  # pending again
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)  # the second while one is pending: raised by the handler at once


def test_outside_the_loop_a_signal_acts_at_once(policy):
    with pytest.raises(Terminated):
        os.kill(os.getpid(), signal.SIGTERM)  # set-up: raised by the handler, no stop point needed


def test_a_signal_during_the_last_step_of_a_block_acts_when_it_closes(policy):
    with pytest.raises(Terminated):
        with stops_deferred():
            os.kill(os.getpid(), signal.SIGTERM)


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

    from scarlib.config.build import build_env
    from scarlib.evaluate.rollout import RandomPolicy, rollout

    cfg = tiny_config()
    env = build_env(cfg.task, cfg.observation, 2, seed=0)
    calls = []
    base = RandomPolicy(env)

    def policy_that_is_terminated(td):
        calls.append(1)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGTERM)  # arrives while the policy (a library call) runs
        return base(td)

    with pytest.raises(Terminated):
        rollout(policy_that_is_terminated, env, steps=10)
    assert len(calls) == 3  # step 3 finished, step 4 never started
