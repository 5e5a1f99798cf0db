import csv
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from dualdrive_training import data as D
from dualdrive_training.detection_data import augment_detection, load_targets
from dualdrive_training.errors import DatasetError


def test_loads_tiny_dataset_into_uint8_tensor(tiny_dataset, tmp_path):
    ds = D.load_dataset(tiny_dataset, cache_dir=tmp_path, show_progress=False)
    assert ds.images.dtype == torch.uint8 and ds.images.shape[1:] == (1, 120, 160)
    assert len(ds) == 8 * 3 * 8 and len(ds.steering) == len(ds)
    assert len(set(ds.conditions.tolist())) == 8
    again = D.load_dataset(tiny_dataset, cache_dir=tmp_path, show_progress=False)  # from cache
    assert torch.equal(again.images, ds.images)
    assert len(ds.labels_sha256) == 64


def test_cached_frames_are_mapped_copy_on_write(tiny_dataset, tmp_path):
    # Parallel runs share the cache's pages; a write through one run's tensor must stay private
    # (the cache on disk is what every later run loads).
    D.load_dataset(tiny_dataset, cache_dir=tmp_path, show_progress=False)
    (cache,) = tmp_path.glob("frames-*.npy")
    on_disk = cache.read_bytes()
    mapped = D.load_dataset(tiny_dataset, cache_dir=tmp_path, show_progress=False)
    maps = Path("/proc/self/maps")
    if maps.is_file():  # Linux: the cache file itself is mapped, not read into a private copy
        assert str(cache.resolve()) in maps.read_text()
    mapped.images[0].fill_(7)
    assert int(mapped.images[0].float().mean()) == 7
    assert cache.read_bytes() == on_disk
    fresh = D.load_dataset(tiny_dataset, cache_dir=tmp_path, show_progress=False)
    assert not torch.equal(fresh.images[0], mapped.images[0])


def test_rerendered_frames_with_identical_labels_miss_the_cache(tiny_dataset, tmp_path):
    # The same drives rendered again with a changed renderer: labels.csv is byte-identical,
    # the pixels are not. The cache must not hand back the old frames, and the content hash
    # (exported as dualdrive.dataset_content_sha256) must tell the two datasets apart.
    cache = tmp_path / "cache"
    old = D.load_dataset(tiny_dataset, cache_dir=cache, show_progress=False)
    rerendered = tmp_path / "rerendered"
    shutil.copytree(tiny_dataset, rerendered)
    frame = rerendered / old.frames[5]
    pixels = np.array(Image.open(frame).convert("L"))
    Image.fromarray(255 - pixels).save(frame)
    new = D.load_dataset(rerendered, cache_dir=cache, show_progress=False)
    assert new.labels_sha256 == old.labels_sha256
    assert new.content_sha256 != old.content_sha256
    assert torch.equal(new.images[5, 0], torch.from_numpy(255 - pixels))
    assert not torch.equal(new.images[5], old.images[5])
    assert torch.equal(new.images[6:], old.images[6:])
    assert len(list(cache.glob("frames-*.npy"))) == 2


def test_rgb_frames_are_converted_to_gray(tmp_path):
    from dualdrive_training.synthetic import make_tiny_dataset

    root = make_tiny_dataset(tmp_path / "rgb", drives_per_condition=1, frames_per_drive=2,
                             rgb=True)
    ds = D.load_dataset(root, show_progress=False)
    assert ds.images.shape == (16, 1, 120, 160)


def test_split_is_by_drive_and_in_proportion(tiny_dataset):
    ds = D.load_dataset(tiny_dataset, show_progress=False)
    tr, va, te = D.split_by_drive(ds.drives, ds.conditions, val_fraction=0.0)
    assert len(va) == 0
    assert set(ds.drives[tr]).isdisjoint(ds.drives[te])
    assert len(tr) + len(te) == len(ds)
    # every condition is represented in the test set
    assert len(set(ds.conditions[te].tolist())) == 8


def test_mirrored_drive_stays_with_its_source():
    drives = np.array(["a", "a", "a-m", "a-m", "b", "b", "b_mirror", "c", "c"])
    conds = np.array(["x"] * 9)
    tr, va, te = D.split_by_drive(drives, conds, test_fraction=0.3, val_fraction=0.0)
    groups_tr = {D._drive_group(d) for d in drives[tr]}
    groups_te = {D._drive_group(d) for d in drives[te]}
    assert groups_tr.isdisjoint(groups_te)


def _copy(tiny_dataset, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(tiny_dataset, dst)
    return dst


def test_missing_labels_file_is_a_clear_error(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="labels.csv is missing"):
        D.load_dataset(tmp_path / "empty", show_progress=False)


def test_missing_column_names_the_column(tiny_dataset, tmp_path):
    root = _copy(tiny_dataset, tmp_path)
    rows = list(csv.reader(open(root / "labels.csv")))
    i = rows[0].index("steering")
    with open(root / "labels.csv", "w", newline="") as f:
        csv.writer(f).writerows([r[:i] + r[i + 1:] for r in rows])
    with pytest.raises(DatasetError, match="steering"):
        D.load_dataset(root, show_progress=False)


def test_bad_steering_value_names_line_and_field(tiny_dataset, tmp_path):
    root = _copy(tiny_dataset, tmp_path)
    text = (root / "labels.csv").read_text().splitlines()
    parts = text[3].split(",")
    parts[4] = "abc"
    text[3] = ",".join(parts)
    (root / "labels.csv").write_text("\n".join(text) + "\n")
    with pytest.raises(DatasetError, match=r"labels.csv:4.*'steering'.*found 'abc'"):
        D.load_dataset(root, show_progress=False)


def test_wrong_image_size_names_file_and_sizes(tiny_dataset, tmp_path):
    root = _copy(tiny_dataset, tmp_path)
    Image.fromarray(np.zeros((100, 100), np.uint8), "L").save(root / "frames/000005.png")
    with pytest.raises(DatasetError, match=r"000005.png.*expected 160x120, found 100x100"):
        D.load_dataset(root, show_progress=False)


def test_rows_without_png_are_skipped(tiny_dataset, tmp_path):
    root = _copy(tiny_dataset, tmp_path)
    (root / "frames/000007.png").unlink()
    ds = D.load_dataset(root, show_progress=False)
    assert len(ds) == 8 * 3 * 8 - 1


def test_augmentation_flips_negate_the_angle():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(400, 1, 120, 160)
    y = torch.linspace(-0.9, 0.9, 400)
    x2, y2 = D.augment_steering(x, y, p=0.5, generator=g)
    changed = (y2 != y)
    assert torch.allclose(y2[changed], -y[changed])
    frac_aug = float(((x2 - x).abs().flatten(1).max(1).values > 0).float().mean())
    assert 0.35 < frac_aug < 0.65  # ~p = 0.5 of the samples are augmented


def test_detection_targets_and_augmentation(tiny_dataset):
    ds = D.load_dataset(tiny_dataset, show_progress=False)
    tg = load_targets(tiny_dataset, ds.frames, 160, 120)
    assert len(tg) == len(ds)
    n = sum(len(t["boxes"]) for t in tg)
    assert n > 0
    allb = torch.cat([t["boxes"] for t in tg])
    assert (allb >= 0).all() and (allb <= 1).all()
    g = torch.Generator().manual_seed(0)
    x2, tg2 = augment_detection(ds.images[:32].float() / 255, tg[:32], p=1.0, generator=g)
    assert x2.shape == (32, 1, 120, 160)
    for t in tg2:
        assert (t["boxes"] >= 0).all() and (t["boxes"] <= 1).all()


def test_training_only_frames_are_appended_with_their_own_drive_ids(tiny_dataset, tmp_path):
    from dualdrive_training.synthetic import make_tiny_dataset

    base = D.load_dataset(tiny_dataset, show_progress=False)
    other = D.load_dataset(make_tiny_dataset(tmp_path / "other", drives_per_condition=1,
                                             frames_per_drive=4, seed=5), show_progress=False)
    both, idx = D.with_training_only(base, [other])
    assert len(both) == len(base) + len(other)
    assert idx.tolist() == list(range(len(base), len(both)))
    assert torch.equal(both.images[idx], other.images)
    assert torch.equal(both.steering[idx], other.steering)
    # the extra drives never merge with the base's drives of the same id
    assert set(both.drives[idx]).isdisjoint(set(both.drives[: len(base)]))
    assert all(d.startswith("x1:") for d in both.drives[idx])
    assert both.labels_sha256 not in (base.labels_sha256, other.labels_sha256)
    same, none = D.with_training_only(base, [])
    assert same is base and len(none) == 0
    small = D.SteeringDataset(root=tmp_path / "small", frames=["a"], drives=np.array(["0"]),
                              conditions=np.array(["city/day/sunny"]),
                              steering=torch.zeros(1), images=torch.zeros(1, 1, 60, 80,
                                                                           dtype=torch.uint8),
                              ticks=np.zeros(1), labels_sha256="0")
    with pytest.raises(DatasetError, match="frame size differs"):
        D.with_training_only(base, [small])


def test_window_view_is_the_second_look_magnified_view_with_its_boxes():
    from dualdrive_training.detector import SECOND_LOOK, crop_to_input

    x = torch.rand(6, 1, 120, 160, generator=torch.Generator().manual_seed(3))
    box = torch.tensor([[0.4, 0.45, 0.55, 0.6], [0.0, 0.1, 0.1, 0.3]])  # 2nd: outside the window
    tg = [{"boxes": box.clone(), "labels": torch.tensor([1, 2]),
           "in_lane": torch.tensor([True, False]), "distance": torch.tensor([20.0, 9.0])}
          for _ in range(6)]
    g = torch.Generator().manual_seed(1)
    y, out = augment_detection(x, tg, p=0.0, generator=g, window=SECOND_LOOK, window_share=1.0,
                               window_jitter=0.0, brightness=(1.0, 1.0))
    zoomed, _ = crop_to_input(x, SECOND_LOOK)
    inner = (..., slice(2, -2), slice(2, -2))  # the crop clamps at its edge, the view does not
    flipped = 0
    for i in range(6):
        same = float((y[i] - zoomed[i])[inner].abs().max()) < 1e-4
        mirrored = float((y[i] - zoomed[i].flip(-1))[inner].abs().max()) < 1e-4
        assert same != mirrored  # brake-proc's second-look input, or its mirror image
        flipped += mirrored
        # the in-window box in window coordinates (mirrored with the image); the other dropped
        expect = torch.tensor([[0.34, 0.4, 0.58, 0.64]])
        if mirrored:
            expect = torch.tensor([[0.42, 0.4, 0.66, 0.64]])
        assert torch.allclose(out[i]["boxes"], expect, atol=1e-5)
        assert out[i]["labels"].tolist() == [1] and out[i]["distance"].tolist() == [20.0]
    assert 0 < flipped < 6
    # window_share 0 keeps the old stream: the same generator seed gives the same samples
    a, _ = augment_detection(x, tg, p=0.5, generator=torch.Generator().manual_seed(4))
    b, _ = augment_detection(x, tg, p=0.5, generator=torch.Generator().manual_seed(4),
                             window=SECOND_LOOK, window_share=0.0)
    assert torch.equal(a, b)
    # about the share asked for becomes the window view, jittered within the window's size
    many = torch.rand(400, 1, 120, 160, generator=torch.Generator().manual_seed(5))
    one = {k: v[:1] for k, v in tg[0].items()}
    _, jit = augment_detection(many, [one] * 400, p=0.0, window=SECOND_LOOK, window_share=0.3,
                               generator=torch.Generator().manual_seed(6))
    changed = [t for t in jit if not torch.equal(t["boxes"], one["boxes"])]
    assert 0.22 < len(changed) / 400 < 0.38
    widths = torch.cat([t["boxes"][:, 2] - t["boxes"][:, 0] for t in changed])
    assert ((widths - 0.24).abs() <= 0.24 * 0.035).all()  # 0.15 / 0.625, size jitter 3%
    with pytest.raises(ValueError, match="window"):
        augment_detection(x, tg, window=(0.5, 0.2, 0.4, 0.8), window_share=0.5)
