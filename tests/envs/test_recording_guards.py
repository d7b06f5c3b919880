"""Guards of long recording runs: one recorder per dataset, and a worker that cannot
start fails the run instead of hanging it."""

import multiprocessing as mp

import pytest

from corevla.envs.langswitch.demos import recording_lock
from corevla.runtime import guarded_worker_init, raise_worker_error


def test_a_second_recorder_into_the_same_dataset_is_refused(tmp_path):
    with recording_lock(tmp_path):
        with pytest.raises(RuntimeError, match=r"being recorded by pid \d+.*rerun of the same command resumes"):
            with recording_lock(tmp_path):
                pass
    with recording_lock(tmp_path):  # the run ended: the next one may record
        pass


def test_a_worker_that_cannot_start_fails_the_first_job():
    ctx = mp.get_context("spawn")
    with ctx.Pool(1, initializer=guarded_worker_init, initargs=(open, "/nonexistent/corevla.lock")) as pool:
        with pytest.raises(RuntimeError, match="could not start: FileNotFoundError"):
            pool.apply(raise_worker_error)
    with ctx.Pool(1, initializer=guarded_worker_init, initargs=(abs, -1)) as pool:
        assert pool.apply(raise_worker_error) is None  # a worker that started runs its jobs
