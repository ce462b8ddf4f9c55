"""nvsm.threads: a block, or a method of an object with ``cfg.threads``, under fewer torch threads."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from nvsm.threads import cpu_threads, threads_of_config


def test_cpu_threads_lowers_the_count_in_the_block_only(two_threads):
    with cpu_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == 2
    with pytest.raises(RuntimeError), cpu_threads(1, "cpu"):  # restored on an error too
        raise RuntimeError("inside")
    assert torch.get_num_threads() == 2
    for n, dev in ((None, "cpu"), (0, "cpu"), (4, "cpu"), (1, "meta")):  # never raised; off the CPU: untouched
        with cpu_threads(n, dev):
            assert torch.get_num_threads() == 2
    with pytest.raises(ValueError, match="threads"), cpu_threads(-1):
        pass


class Counter:
    """An object with the settings :func:`threads_of_config` reads: ``cfg.threads`` and ``device``."""

    def __init__(self, threads, device="cpu"):
        self.cfg = SimpleNamespace(threads=threads)
        self.device = torch.device(device)

    @threads_of_config
    def seen(self, plus: int = 0) -> int:
        """The thread count inside the method (plus ``plus``: arguments pass through)."""
        return torch.get_num_threads() + plus


def test_threads_of_config_runs_the_method_under_its_objects_count(two_threads):
    assert Counter(1).seen() == 1 and torch.get_num_threads() == 2
    assert Counter(1).seen(plus=10) == 11
    assert Counter(None).seen() == 2 and Counter(1, "meta").seen() == 2
    assert Counter.seen.__name__ == "seen" and "thread count" in Counter.seen.__doc__  # functools.wraps


def test_library_calls_leave_the_callers_thread_count_as_it_was(two_threads, tmp_path, tiny_data):
    """load_run, predict (one photo, a list, a bad box), predict_prepared and evaluate run their
    small-tensor work under fewer threads, and hand the caller's count back (here 2: above the
    pose settings' 1, so the scoped change happens)."""
    import numpy as np

    import nvsm
    from common import make_run

    run = nvsm.load_run(make_run(tmp_path / "run"))
    assert torch.get_num_threads() == 2
    run.pose_config.steps = 2
    photo = np.random.default_rng(0).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    seen = []
    real = run.model.features

    def features(x):
        seen.append(torch.get_num_threads())
        return real(x)

    run.model.features = features
    run.predict(photo, box=(20, 30, 140, 90))
    assert seen and set(seen) == {1} and torch.get_num_threads() == 2  # lowered inside, restored
    run.predict([photo, photo])
    run.predict_prepared([run.prepare(photo, None)])
    with pytest.raises(ValueError):
        run.predict(photo, box=(20, 30, 10, 90))
    assert torch.get_num_threads() == 2
    nvsm.evaluate(run, tiny_data, "test", limit=1, steps=2, progress=False)
    assert torch.get_num_threads() == 2
