"""bench.interleaved: the pairs alternate, and each side's median is its own calls' median."""

from grasp_viz import bench


def test_interleaved_alternates_and_takes_each_sides_median(monkeypatch):
    now, calls = [0.0], []
    # On a fake clock: a's timed calls take 2, 10 and 2 ticks, b's 1 each; the warm-ups none.
    # The medians are 2 and 1 (a mean would be 4.7 for a: one slow call must not move it).
    durations = {"a": iter([0, 2, 10, 2]), "b": iter([0, 1, 1, 1])}

    def side(name):
        def f():
            calls.append(name)
            now[0] += next(durations[name])
        return f

    monkeypatch.setattr(bench.time, "perf_counter", lambda: now[0])
    assert bench.interleaved(side("a"), side("b"), 3) == (2, 1)
    assert calls == ["a", "b"] * 4  # one warm-up each, then strictly alternating
