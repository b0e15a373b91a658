"""The run's ETA: each stage's from its own rate, the rest from the stages' shares."""

import pytest

from aeromap.eta import SHARES, RunClock, shares_for


class FakeClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def run(shares: dict, timeline: list[tuple[float, str, int, int]]):
    """The estimates of a run whose reports ``(seconds, stage, done, total)`` come at those times."""
    clock = FakeClock()
    eta = RunClock(shares, clock=clock)
    out = []
    for at, stage, done, total in timeline:
        clock.now = at
        out.append(eta.update(stage, done, total))
    return out


SHARES_AB = {"a": 1, "b": 3}


def test_a_stage_eta_comes_from_its_own_rate():
    first, later = run(SHARES_AB, [(0, "a", 0, 100), (5, "a", 10, 100)])
    assert first.stage_eta_s is None and first.run_eta_s is None      # no rate yet
    assert later.stage_eta_s == pytest.approx(45)
    assert later.percent == pytest.approx(100 * 0.1 / 4)
    assert later.run_eta_s == pytest.approx(45 + 3 * 50)              # b: 3 shares of a's 50 s


def test_the_stages_to_come_are_timed_by_the_shares_of_those_done():
    *_, start_b = run(SHARES_AB, [(0, "a", 0, 10), (10, "a", 10, 10), (10, "b", 0, 10)])
    assert start_b.run_eta_s == pytest.approx(30)                     # 10 s per share point
    assert start_b.percent == pytest.approx(25)


def test_a_stage_slower_than_its_share_shows_at_once():
    *_, half_b = run(SHARES_AB, [(0, "a", 0, 10), (10, "a", 10, 10), (10, "b", 0, 10), (50, "b", 5, 10)])
    assert half_b.stage_eta_s == pytest.approx(40)                    # its own rate, not the shares'
    assert half_b.run_eta_s == pytest.approx(40)


def test_a_machine_twice_as_slow_gives_twice_the_eta():
    timeline = [(0, "photos", 0, 9), (2, "photos", 9, 9), (2, "features", 0, 9), (8, "features", 3, 9)]
    fast = run(SHARES["full"], timeline)[-1]
    slow = run(SHARES["full"], [(2 * t, *rest) for t, *rest in timeline])[-1]
    assert slow.run_eta_s == pytest.approx(2 * fast.run_eta_s)
    assert fast.percent == slow.percent


def test_a_stage_outside_the_shares_has_its_own_eta_only():
    *_, other = run(SHARES_AB, [(0, "a", 10, 10), (4, "c", 0, 2), (6, "c", 1, 2)])
    assert other.stage_eta_s == pytest.approx(2)
    assert other.run_eta_s == pytest.approx(2)


def test_the_command_line_has_no_zip_and_the_server_tiles_before_it():
    assert "zip" not in shares_for("full", zipped=False)
    assert list(shares_for("full", tiles=True))[-2:] == ["tiles", "zip"]


def test_without_shares_the_stage_is_the_run():
    *_, only = run({}, [(0, "render", 0, 4), (3, "render", 1, 4)])
    assert only.percent == pytest.approx(25)
    assert only.stage_eta_s == only.run_eta_s == pytest.approx(9)
