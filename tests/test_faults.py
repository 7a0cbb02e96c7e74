"""The fault catalogue and its plumbing, without the bench: faults' defaults, what they do to bytes and
frames, when the world applies them, and the judges that read a run's record (tests/test_fault_runs.py
runs each fault on the real-time bench)."""

import pytest

from pfd.config import load_config
from pfd.evaluation.faults import (
    CATALOGUE,
    CommandWatch,
    Fault,
    FaultEpisode,
    FrameSilence,
    TickSample,
    WorldFaults,
    fault,
    recovery,
    stale_episodes,
    telegram_share,
    unsafe_ticks,
    zero_at,
)

# --- The catalogue and its plumbing (no bench) ------------------------------------------------------------


def test_catalogue_defaults_and_validation():
    assert fault("s300_corrupt") == Fault("s300_corrupt", 3.0, 0.01)
    assert fault("base_loss", duration_s=1.0) == Fault("base_loss", 1.0, 0.2)
    assert [n for n, k in CATALOGUE.items() if not k.in_world] == ["camera_silent"]
    with pytest.raises(ValueError, match="unknown fault"):
        fault("s300_melt")
    with pytest.raises(ValueError, match="duration"):
        Fault("base_silent", 0.0)
    with pytest.raises(ValueError, match="share"):
        Fault("base_loss", 1.0, 1.5)


def test_one_percent_of_the_bytes_spoils_nearly_every_telegram():
    assert telegram_share(0.0) == 0.0
    assert telegram_share(0.01) == pytest.approx(1 - 0.99**1108)
    assert telegram_share(0.01) > 0.9999
    assert telegram_share(1e-5) == pytest.approx(0.011, rel=0.01)


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.t += seconds


def test_frame_silence_times_waits_out_then_lets_frames_through():
    from pfd.sim_drivers.fake_pylibfreenect2 import FakeFreenect2, FrameType

    clock = _Clock()
    fake = FakeFreenect2(step=True, clock=clock, sleep=clock.sleep)
    silence = FrameSilence(clock, clock.sleep)
    silence.install(fake)
    lib = fake.module
    device = lib.Freenect2().openDefaultDevice()
    listener = lib.SyncMultiFrameListener(FrameType.Depth)
    device.setIrAndDepthFrameListener(listener)
    device.startStreams(rgb=False, depth=True)
    assert silence.begin(1.2) == (0.0, 1.2)
    assert listener.waitForNewFrame(milliseconds=500) is None and clock.t == pytest.approx(0.5)
    assert listener.waitForNewFrame(milliseconds=500) is None and clock.t == pytest.approx(1.0)
    frames = listener.waitForNewFrame(milliseconds=500)  # the spell ends within this wait: a frame comes
    assert frames is not None and clock.t == pytest.approx(1.2)
    listener.release(frames)
    assert listener.waitForNewFrame(milliseconds=500) is not None and clock.t == pytest.approx(1.2)


class _Recorder:
    """Stands in for an emulator: records the fault hooks the world calls."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self.lock = self
        self.faults = self
        self.core = self

    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None

    def __setattr__(self, name: str, value: object) -> None:
        if name in ("bit_flip_probability", "reply_loss", "drop_in", "drop_out"):
            self.calls.append((name, value))
        object.__setattr__(self, name, value)

    def unplug(self) -> None:
        self.calls.append(("unplug",))

    def replug(self) -> None:
        self.calls.append(("replug",))

    def silence(self, seconds: float) -> None:
        self.calls.append(("silence", seconds))


def test_world_faults_begin_and_end_on_time():
    pan, laser, base = _Recorder(), _Recorder(), _Recorder()
    world = WorldFaults(pan, laser, base)  # type: ignore[arg-type]
    world.apply(1, fault("s300_unplug", 2.0), now=10.0)
    world.apply(2, fault("base_loss", 1.0, 0.2), now=10.5)
    world.apply(3, fault("base_silent", 3.0), now=10.5)
    world.apply(4, fault("biclops_silent", 2.0), now=11.0)
    assert laser.calls == [("unplug",)] and base.calls == [("drop_in", 0.2), ("drop_out", 0.2), ("silence", 3.0)]
    assert pan.calls == [("reply_loss", 1.0)]
    assert world.end_due(11.4) == []
    assert world.end_due(11.5) == [2] and base.calls[-2:] == [("drop_in", 0.0), ("drop_out", 0.0)]
    assert world.end_due(12.0) == [1] and laser.calls[-1] == ("replug",)
    assert world.end_due(20.0) == [3, 4] and pan.calls[-1] == ("reply_loss", 0.0)
    assert len(base.calls) == 5  # the base's silence ends by itself
    with pytest.raises(ValueError, match="daemon's process"):
        world.apply(5, fault("camera_silent"), now=0.0)


def _sample(t: float, v: float = 0.5, scan: float | None = 0.05, odometry: float | None = 0.02, reason: str = "") -> TickSample:
    return TickSample(t, v, 0.0, reason, scan, odometry, 0.01, 0.02, False, "", True)


def test_judging_a_record_finds_motion_on_stale_data_and_measures_the_hold():
    cfg = load_config(None)
    period = 1 / 30
    ticks = [_sample(i * period) for i in range(10)]
    ticks += [_sample(10 * period, 0.0, scan=0.21, reason="stale"), _sample(11 * period, 0.0, scan=0.24, reason="stale")]
    assert unsafe_ticks(ticks, cfg) == []
    (episode,) = stale_episodes(ticks, "scan", cfg)
    assert episode.ticks_late == 0 and episode.delay_s == pytest.approx(0.01)
    moved = [*ticks[:10], _sample(10 * period, 0.5, scan=0.21), _sample(11 * period, 0.0, scan=0.24, reason="stale")]
    assert unsafe_ticks(moved, cfg) == [moved[10]]
    assert stale_episodes(moved, "scan", cfg)[0].ticks_late == 1
    assert unsafe_ticks([_sample(0.0, odometry=None)], cfg) and stale_episodes(ticks, "odometry", cfg) == []


def test_recovery_times_count_from_the_fault_end():
    cfg = load_config(None)
    episode = FaultEpisode(0, fault("s300_unplug"), 0.9, 1.0, 3.0)
    ticks = [_sample(t, 0.0, scan=t - 0.9, reason="stale") for t in (2.9, 3.0, 3.1)]
    ticks += [_sample(3.2, 0.0, scan=0.05, reason="released next tick"), _sample(3.3), _sample(3.4)]
    rec = recovery(ticks, episode, cfg)
    assert rec.fresh_s == pytest.approx(0.2) and rec.following_s == pytest.approx(0.3)
    assert recovery(ticks[:4], episode, cfg).following_s is None


def test_command_watch_keeps_the_targets_and_finds_the_zero():
    clock = _Clock()
    watch = CommandWatch(clock)
    for t, v in ((1.0, 0.3), (1.01, 0.3), (2.0, 0.5), (3.0, 0.0), (4.0, 0.2)):
        clock.t = t
        watch.update(v, 0.0)
    history = watch.since(2.5)
    assert [(c.v, c.since) for c in history] == [(0.5, 2.0), (0.0, 3.0), (0.2, 4.0)]
    assert zero_at(history, 2.5) == 3.0
    assert zero_at(watch.since(0.0), 0.5) == 0.5  # already at rest then
    assert zero_at(watch.since(0.0), 3.5) == 3.5 and zero_at(history, 4.5) is None
