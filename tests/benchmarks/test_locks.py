import threading
import time

from benchmarks.bypass import runner
from benchmarks.bypass.runner import BypassProfile, ensure_dataset
from benchmarks.common.locks import exclusive, lock_path


def test_a_second_holder_waits_until_the_first_releases(tmp_path):
    target = tmp_path / "dataset"
    order, waits = [], []
    inside = threading.Event()

    def first():
        with exclusive(target):
            inside.set()
            time.sleep(0.5)
            order.append("first done")

    thread = threading.Thread(target=first)
    thread.start()
    inside.wait()
    with exclusive(target, on_wait=waits.append):
        order.append("second in")
    thread.join()
    assert order == ["first done", "second in"]
    assert len(waits) == 1 and str(lock_path(target)) in waits[0]
    with exclusive(target, on_wait=waits.append):  # free again: no wait
        pass
    assert len(waits) == 1


def test_the_lock_is_released_when_its_block_raises(tmp_path):
    target, waits = tmp_path / "dataset", []
    try:
        with exclusive(target):
            raise RuntimeError("recording failed")
    except RuntimeError:
        pass
    done = threading.Event()

    def other():  # another open of the lock file: it would wait forever on a lock still held
        with exclusive(target, on_wait=waits.append):
            done.set()

    thread = threading.Thread(target=other, daemon=True)
    thread.start()
    assert done.wait(5) and waits == []


def test_two_runs_started_together_record_the_dataset_once_and_both_get_it(tmp_path, monkeypatch):
    profile = BypassProfile(seeds=(0,), demos=2, steps=1, eval_episodes=1, image_size=16)
    recordings = []
    record = runner.record_bypass_demos

    def slow_record(*args, **kwargs):
        recordings.append(args[0])
        time.sleep(0.5)  # the window in which a second run used to find no marker and delete the folder
        return record(*args, **kwargs)

    monkeypatch.setattr(runner, "record_bypass_demos", slow_record)
    results, errors = [], []

    def run():
        try:
            results.append(ensure_dataset(profile, tmp_path, log=lambda _: None))
        except Exception as error:
            errors.append(error)

    threads = [threading.Thread(target=run) for _ in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == []
    assert len(recordings) == 1
    (root_a, summary_a), (root_b, summary_b) = results
    assert root_a == root_b and (root_a / "cfvla_bench_dataset.json").is_file()
    assert summary_a == summary_b and summary_a["episodes"] == 2
