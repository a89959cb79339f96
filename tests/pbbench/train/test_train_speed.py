"""`pbbench perf data`'s measurement: loader rates against the training consumption rate."""

from conftest import scene_seed_store

from pbbench.train import measure_data_speed


def test_data_speed_reports_each_read_path_and_its_ratio_to_training(tmp_path):
    """Both read paths are timed per worker count and each ratio is that rate over the fastest training stage."""
    store = scene_seed_store(tmp_path)
    out = measure_data_speed(store.path, seconds=0.2, workers=(0,), batch_size=16)
    consume = out["train_consumption_samples_per_s"]
    assert consume > 0
    for read in ("zarr", "in_memory"):
        rate = out[f"loader/{read}/workers0_samples_per_s"]
        assert rate > 0 and out[f"loader/{read}/workers0_ratio"] == rate / consume
