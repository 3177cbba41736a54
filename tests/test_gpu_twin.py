"""The CPU twins of the GPU run's CUDA branches (no GPU here): bench/gpu.py end to end on the CPU,
the loader with an explicit device, amp_dtype off CUDA, the on-device normalisation's formula."""
import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from datagen.loader import PairLoader
from datagen import DatagenError
from datagen.loader.slots import IMAGENET_MEAN, IMAGENET_STD, normalise, on_device_normalise
from datagen.model.device import amp_dtype, pick_device

torch.set_num_threads(2)
ROOT = Path(__file__).resolve().parents[1]


def load_gpu_bench():
    spec = importlib.util.spec_from_file_location("bench_gpu", ROOT / "bench" / "gpu.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    gpu = load_gpu_bench()
    out = tmp_path_factory.mktemp("gpu")
    result = gpu.run(gpu.parse(["--device", "cpu", "--smoke", "--steps", "2", "--test-pairs", "8",
                                "--views", "8", "--out", str(out)]))
    return gpu, out, result


def test_smoke_run_trains_resumes_evaluates_and_reports(smoke):
    gpu, out, r = smoke
    assert json.loads((out / "gpu.json").read_text())["steps"] == r["steps"] == 2
    assert r["resumed_at"] == 1 and r["steps_run"] == 2  # one step, checkpoint, resume, one step
    log = [json.loads(x) for x in (out / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in log] == [1, 2]
    assert r["first_loss"] == log[0]["loss"] and r["last_loss"] == log[1]["loss"]
    assert r["amp"] == "fp32" and r["peak_gpu_mem_gib"] is None and r["device"] == "cpu"
    assert 0 <= r["loader_share"] < 1 and r["loader_wait_s"] >= 0
    assert r["eval"]["all"]["n"] == 8
    # On the CPU the "device" side is the same fp32 computation: the check must agree exactly.
    c = r["loss_check"]
    assert c["device_dtype"] == "fp32" and c["rel_diff"] == 0.0 and c["match"]
    # The oracle for an untrained model: near-uniform logits give each of the three heads a cross-
    # entropy of ln 360 (measured at width 0.125: 17.614 against 17.658, first step and loss check alike).
    assert abs(log[0]["loss"] - 3 * math.log(360)) < 0.1 and abs(c["cpu_fp32"] - 3 * math.log(360)) < 0.1


def test_loss_check_flags_a_mismatch(smoke, monkeypatch):
    gpu, out, _ = smoke
    real = gpu.rotation_loss
    calls = []

    def skewed(logits, batch):  # the second (device) call reads 5 % high
        loss, parts = real(logits, batch)
        calls.append(1)
        return (loss * 1.05 if len(calls) == 2 else loss), parts

    monkeypatch.setattr(gpu, "rotation_loss", skewed)
    c = gpu.loss_check(out / "data", torch.device("cpu"), batch_size=2, image_size=64, rtol=2e-2)
    assert not c["match"] and c["rel_diff"] == pytest.approx(0.05, rel=1e-3)


def test_amp_dtype_is_none_off_cuda_and_pick_device_honours_cpu():
    assert amp_dtype(torch.device("cpu")) is None
    assert pick_device("cpu") == torch.device("cpu")
    if not torch.cuda.is_available():
        assert pick_device(None) == torch.device("cpu")
        with pytest.raises(DatagenError, match="CUDA is not available"):
            PairLoader("unused", device="cuda")


def test_loader_with_device_cpu_gives_the_same_batches(smoke):
    _, out, _ = smoke
    kw = dict(split="train", batch_size=3, image_size=64, shuffle=False, num_workers=0)
    a = list(PairLoader(out / "data", device="cpu", **kw))
    b = list(PairLoader(out / "data", device=None, **kw))
    assert len(a) == len(b) > 0
    for x, y in zip(a, b):
        assert x["img1"].device.type == "cpu" and x["img1"].dtype == torch.float32
        for k in ("img1", "img2", "rel_yaw_bin", "pitch1_bin", "pitch2_bin"):
            assert torch.equal(x[k], y[k])


def test_on_device_normalisation_matches_the_cpu_planes():
    """The CUDA branch of slots.to_tensors normalises on the device (slots.on_device_normalise); run
    on the CPU it agrees with the CPU path (cv2) and a plain oracle, with and without normalize."""
    g = np.random.default_rng(0)
    u8 = g.integers(0, 256, (2, 3, 8, 8), dtype=np.uint8)
    oracle = (u8 / 255.0 - IMAGENET_MEAN.reshape(1, 3, 1, 1)) / IMAGENET_STD.reshape(1, 3, 1, 1)
    got = on_device_normalise(torch.from_numpy(u8), torch.device("cpu"))
    assert got.dtype == torch.float32
    np.testing.assert_allclose(got.numpy(), oracle, atol=1e-5)
    np.testing.assert_allclose(normalise(u8), oracle, atol=1e-5)
    plain = on_device_normalise(torch.from_numpy(u8), torch.device("cpu"), normalize=False).numpy()
    np.testing.assert_allclose(plain, u8 / 255.0, atol=1e-6)
    np.testing.assert_allclose(normalise(u8, normalize=False), u8 / 255.0, atol=1e-6)

