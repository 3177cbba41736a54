"""A batch's memory: planar RGB conversion, the workers' shared-memory slot ring, a pool of reused
arrays, and the hand-over as torch tensors (pinned, normalised on the GPU for a CUDA device).

A worker writes each batch's images straight into a shared-memory slot in their final form, so
the main process does no image work and copies nothing on the CPU.
"""
from __future__ import annotations

import sys
import weakref
from typing import Sequence

import cv2
import numpy as np
import torch

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


def blob_params(dtype, normalize: bool = True):
    """cv2 settings that turn BGR uint8 images into planar RGB `dtype`: uint8 as they are, float32
    ImageNet-normalised ((x/255 - mean) / std), or in [0, 1] when not `normalize`."""
    p = cv2.dnn.Image2BlobParams()
    p.swapRB = True
    if np.dtype(dtype) == np.uint8:
        p.ddepth = cv2.CV_8U
    else:
        p.ddepth = cv2.CV_32F
        std, mean = (IMAGENET_STD, IMAGENET_MEAN) if normalize else (np.ones(3), np.zeros(3))
        p.scalefactor = (*(1 / (255 * std)).tolist(), 0.0)
        p.mean = (*(255 * mean).tolist(), 0.0)  # subtracted before scaling
    return p


def planes(images: Sequence[np.ndarray], out: np.ndarray, params) -> np.ndarray:
    """BGR (S,S,3) images -> `out` (B,3,S,S), RGB, in one cv2 pass straight into `out` (a worker's
    shared-memory slot), so that the main process does no image work at all."""
    res = cv2.dnn.blobFromImagesWithParams(list(images), out, params)
    if res is not out:  # written elsewhere (a binding that could not use `out`): still correct
        out[...] = res
    return out


def planar_rgb(images: Sequence[np.ndarray], out: np.ndarray | None = None) -> np.ndarray:
    """BGR (S,S,3) images -> one uint8 (B,3,S,S) RGB array."""
    h, w = images[0].shape[:2]
    out = np.empty((len(images), 3, h, w), np.uint8) if out is None else out
    return planes(images, out, blob_params(np.uint8))


def collate(samples: list[dict], images: np.ndarray, params) -> dict:
    """A batch as numpy; the images go into `images` (2,B,3,S,S) (a worker's shared-memory slot or a
    pooled array), so the batch itself carries no image bytes."""
    for i, k in enumerate(("img1", "img2")):
        planes([s[k] for s in samples], images[i], params)
    return {
        **{k: np.array([s[k] for s in samples], np.int64) for k in ("rel_yaw_bin", "pitch1_bin", "pitch2_bin")},
        "rotation": np.array([s["rotation"] for s in samples], np.float32).reshape(-1, 3, 3),
        "overlap": np.array([s["overlap"] for s in samples], np.int64),
        "pair_id": [s["pair_id"] for s in samples],
        **{k: np.stack([s[k] for s in samples]) for k in VIEW_OUTPUTS if k in samples[0]},
    }


# what PairLoader's resize="letterbox", intrinsics=True and fields= add to a sample (decode_pair_views)
VIEW_OUTPUTS = ("mask1", "mask2", "K1", "K2", "up1", "up2", "latitude1", "latitude2")


class SlotRing:
    """Shared-memory slots through which workers hand over a batch's images, already in their final
    form (normalised float32, or uint8 for a CUDA device).

    Pickling 8 MB through the DataLoader's pipe, or a fresh shared-memory segment per batch, costs
    about as much as decoding the batch. On the CPU a slot becomes the batch's tensor as it is (no
    copy) and goes back to its worker when that tensor and all its views are gone. A caller that
    keeps many batches would starve the worker, so past `keep` live slots per worker a batch is
    copied out and its slot freed at once. A semaphore per worker counts its free slots and a
    shared flag per slot says which are free."""

    def __init__(self, workers: int, slots: int, shape: tuple[int, ...], dtype=torch.float32, keep: int = 2):
        import multiprocessing

        # keep + the 2 batches a torch DataLoader has in flight per worker (prefetch_factor)
        self.slots, self.keep = max(slots, keep + 2), keep
        self.data = torch.empty((workers, self.slots, *shape), dtype=dtype).share_memory_()
        self.busy = torch.zeros((workers, self.slots), dtype=torch.uint8).share_memory_()
        self.free = [multiprocessing.get_context().Semaphore(self.slots) for _ in range(workers)]
        self.held: list[set[int]] = [set() for _ in range(workers)]  # main process: slots the caller has
        self._np = None

    def __getstate__(self):
        return {**self.__dict__, "_np": None}

    def fits(self, workers: int, shape: tuple[int, ...], dtype) -> bool:
        return tuple(self.data.shape) == (workers, self.slots, *shape) and self.data.dtype == dtype

    def reset(self) -> bool:
        """Ready for a new set of workers (the last ones have exited); False while the caller still
        holds one of its slots (a new ring is needed then). Reusing saves ~25 ms per worker and epoch:
        allocating shared memory and faulting its pages in again."""
        import multiprocessing

        if any(self.held):
            return False
        self.busy.zero_()
        self.free = [multiprocessing.get_context().Semaphore(self.slots) for _ in self.free]
        return True

    def array(self) -> np.ndarray:
        if self._np is None:
            self._np = self.data.numpy()
        return self._np

    def claim(self, worker: int) -> tuple[int, np.ndarray]:
        """(slot, array) for this worker's next batch; waits while all its slots are in use."""
        self.free[worker].acquire()
        busy = self.busy.numpy()[worker]
        j = int(np.flatnonzero(busy == 0)[0])
        busy[j] = 1
        return j, self.array()[worker, j]

    def release(self, worker: int, j: int) -> None:
        self.held[worker].discard(j)
        self.busy.numpy()[worker, j] = 0
        self.free[worker].release()

    def take(self, worker: int, j: int, copy: bool = False) -> torch.Tensor:
        """The slot as a tensor: the shared memory itself, freed when the tensor is gone; a copy
        (and the slot freed now) when `copy` or the caller already holds `keep` of this worker's."""
        if copy or len(self.held[worker]) >= self.keep:
            t = torch.from_numpy(self.array()[worker, j].copy())
            self.release(worker, j)
            return t
        view = self.array()[worker, j]  # an array object of its own: it lives as long as the tensor's storage
        self.held[worker].add(j)
        weakref.finalize(view, self.release, worker, j).atexit = False
        return torch.from_numpy(view)


_SCALE = (1 / (IMAGENET_STD * 255)).reshape(1, 3, 1, 1)
_SHIFT = (-IMAGENET_MEAN / IMAGENET_STD).reshape(1, 3, 1, 1)


class BufferPool:
    """Output arrays reused once nothing else refers to them (a tensor made by torch.from_numpy, or
    any view of it, holds a reference). Fresh 4 MB arrays per batch cost page faults each time
    malloc hands memory back to the system: 3-4x the conversion itself."""

    def __init__(self, size: int = 8):
        self.size, self.arrays = size, []

    def get(self, shape, dtype) -> np.ndarray:
        for a in self.arrays:
            if a.shape == shape and a.dtype == dtype and sys.getrefcount(a) <= 3:  # list, loop var, call
                return a
        a = np.empty(shape, dtype)
        self.arrays = (self.arrays + [a])[-self.size:]
        return a


def normalise(images: np.ndarray, normalize: bool = True, out: np.ndarray | None = None) -> np.ndarray:
    """(B,3,S,S) uint8 RGB -> float32: ImageNet mean/std, or [0, 1] when not normalize.

    One cv2 pass per plane (u8 -> a*x + b in float32): about 1.4x faster than numpy's mul + add."""
    scale = _SCALE.ravel().tolist() if normalize else [1 / 255] * 3
    shift = _SHIFT.ravel().tolist() if normalize else [0.0] * 3
    out = np.empty(images.shape, np.float32) if out is None else out
    for i in range(images.shape[0]):
        for c in range(images.shape[1]):
            cv2.addWeighted(images[i, c], scale[c], images[i, c], 0.0, shift[c], dst=out[i, c], dtype=cv2.CV_32F)
    return out


def on_device_normalise(images: torch.Tensor, device: torch.device, normalize: bool = True) -> torch.Tensor:
    """uint8 images (..., 3, H, W) -> float32 on `device`, normalised there: x * scale + shift (the CUDA
    branch of to_tensors; on the CPU it gives what `normalise` gives, which the tests check)."""
    scale, shift = ((torch.as_tensor(a, device=device) for a in (_SCALE, _SHIFT)) if normalize else
                    (torch.tensor(1 / 255, device=device), torch.tensor(0.0, device=device)))
    return images.to(device, non_blocking=True).float().mul_(scale).add_(shift)


def to_tensors(batch: dict, normalize: bool = True, device: torch.device | None = None,
               ring: SlotRing | None = None) -> dict:
    """The numpy batch as torch tensors on `device`. The images are already final on the CPU (the
    worker's slot itself, see SlotRing.take, or the batch's pooled `_images`); for CUDA they are
    uint8, pinned (a copy: the slot is free after it), then normalised on the GPU."""
    cuda = device is not None and device.type == "cuda"
    slot, images = batch.pop("_slot", None), batch.pop("_images", None)
    if slot is not None and cuda:
        images = torch.from_numpy(ring.array()[slot]).pin_memory()
        ring.release(*slot)
    elif slot is not None:
        images = ring.take(*slot)
    else:
        images = torch.from_numpy(images)
        images = images.pin_memory() if cuda else images
    out = {"img1": images[0], "img2": images[1]}
    for k, v in batch.items():
        out[k] = torch.from_numpy(v) if isinstance(v, np.ndarray) else v
    if cuda:
        for k in ("img1", "img2"):
            out[k] = on_device_normalise(out[k], device, normalize)
    if device is not None:
        out = {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in out.items()}
    return out
