"""The virtual MABX's fault injector: each fault does what its name says, counted, and repeatably."""

from __future__ import annotations

import numpy as np
import pytest

from h2df_mabx_bridge.faults import FaultConfig, FaultInjector


def run(config: FaultConfig, cycles: int = 10, seed: int = 0, step_s: float = 0.08) -> tuple[list, FaultInjector]:
    """Submit reports b"0", b"1", ... one per ``step_s``; return (time sent, datagram) as they went out."""
    injector = FaultInjector(config, np.random.default_rng(seed))
    sent = []
    for k in range(cycles):
        injector.submit(k, str(k).encode(), k * step_s)
        sent += [(k * step_s, d) for d in injector.due(k * step_s)]
    injector.release_held(cycles * step_s)
    sent += [(cycles * step_s + 10.0, d) for d in injector.due(cycles * step_s + 10.0)]
    return sent, injector


def datagrams(sent: list) -> list[bytes]:
    return [d for _, d in sent]


def test_without_faults_every_report_goes_out_at_once_in_order():
    sent, injector = run(FaultConfig())
    assert sent == [(k * 0.08, str(k).encode()) for k in range(10)]
    assert injector.idle


@pytest.mark.parametrize("fraction, counter, expected", [
    ("drop_fraction", "dropped", []),
    ("duplicate_fraction", "duplicated", [b"0", b"0", b"1", b"1", b"2", b"2"]),
    ("delay_fraction", "delayed", [b"0", b"1", b"2"]),
])
def test_each_fault_applied_to_every_report(fraction, counter, expected):
    sent, injector = run(FaultConfig(**{fraction: 1.0}), cycles=3)
    assert datagrams(sent) == expected
    assert getattr(injector.counters, counter) == 3


def test_a_delayed_report_goes_out_delay_s_later():
    injector = FaultInjector(FaultConfig(delay_fraction=1.0, delay_s=0.3), np.random.default_rng(0))
    injector.submit(0, b"0", 1.0)
    assert injector.due(1.29) == [] and injector.next_release_s == pytest.approx(1.3)
    assert injector.due(1.3) == [b"0"]


def test_a_reordered_report_goes_out_after_the_next_one():
    sent, injector = run(FaultConfig(reorder_fraction=1.0), cycles=4)
    assert datagrams(sent) == [b"1", b"0", b"3", b"2"]
    assert injector.counters.reordered == 2


def test_a_corrupted_report_differs_in_exactly_one_bit():
    sent, injector = run(FaultConfig(corrupt_fraction=1.0), cycles=5)
    for k, datagram in enumerate(datagrams(sent)):
        difference = int.from_bytes(datagram, "big") ^ int.from_bytes(str(k).encode(), "big")
        assert bin(difference).count("1") == 1
    assert injector.counters.corrupted == 5


def test_a_silence_sends_nothing_for_its_cycles():
    sent, injector = run(FaultConfig(silence_at_cycle=3, silence_cycles=4))
    assert datagrams(sent) == [str(k).encode() for k in (0, 1, 2, 7, 8, 9)]
    assert [injector.is_silent(k) for k in (2, 3, 6, 7)] == [False, True, True, False]
    assert injector.counters.silenced == 4


def test_faults_stay_inside_their_window_and_repeat_with_the_seed():
    config = FaultConfig(drop_fraction=0.5, faults_from_cycle=20, faults_until_cycle=80)
    sent, injector = run(config, cycles=100, seed=3)
    numbers = [int(d) for d in datagrams(sent)]
    assert set(range(20)) | set(range(80, 100)) <= set(numbers)
    assert 10 < injector.counters.dropped < 50 and len(numbers) == 100 - injector.counters.dropped
    assert datagrams(run(config, cycles=100, seed=3)[0]) == datagrams(sent)
    assert datagrams(run(config, cycles=100, seed=4)[0]) != datagrams(sent)


@pytest.mark.parametrize("fields, match", [
    ({"drop_fraction": 1.5}, "drop_fraction=1.5: must be a fraction"),
    ({"drop_fraction": 0.6, "corrupt_fraction": 0.6}, "add up to 1.200"),
    ({"delay_s": -0.1}, "delay_s=-0.1"),
    ({"silence_cycles": -2}, "silence_cycles=-2"),
])
def test_fault_config_refuses_nonsense(fields, match):
    with pytest.raises(ValueError, match=match):
        FaultConfig(**fields)
