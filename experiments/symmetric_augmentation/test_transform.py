"""The symmetric augmentation: every sample is one of its 8 symmetric copies,
all 8 occur, labels stay, and through the core's batch-transform seam the
batch is a function of (seed, step)."""

import numpy as np

from epi_orm_keras.config import PatchConfig
from epi_orm_keras import cache, epi, sampling, symmetry
from experiments.symmetric_augmentation.transform import symmetric_copies


def test_each_sample_is_one_of_its_symmetric_copies(synthetic_small):
    ys, xs = np.mgrid[8:56:3, 8:56:3]
    px, py = epi.cut_patch_pairs(epi.stacks_from_light_field(synthetic_small, PatchConfig()), ys.ravel(),
                                 xs.ravel())
    gx, gy = symmetric_copies(px, py, np.random.default_rng(3))
    used = set()
    for i in range(len(px)):
        hits = [s for s in symmetry.SYMMETRIES
                if all(np.array_equal(got, want[0]) for got, want in zip(
                    (gx[i], gy[i]), symmetry.apply_symmetry(px[i:i + 1], py[i:i + 1], s)))]
        assert hits, i
        used.update(hits)
    assert len(used) == 8
    a = symmetric_copies(px, py, np.random.default_rng(1))
    b = symmetric_copies(px, py, np.random.default_rng(1))
    np.testing.assert_array_equal(a[0], b[0])


def test_patch_dataset_transforms_as_a_function_of_the_step(synthetic_small):
    stacks = epi.stacks_from_light_field(synthetic_small, PatchConfig())
    scenes = [cache.CachedScene.from_stacks("s", stacks, synthetic_small.gt_disp)]
    plain = sampling.PatchDataset(scenes, 16, 4, seed=2)
    augmented = sampling.PatchDataset(scenes, 16, 4, seed=2, transform=symmetric_copies)
    late = sampling.PatchDataset(scenes, 16, 1, seed=2, first_step=3, transform=symmetric_copies)
    np.testing.assert_array_equal(augmented[3][0]["input_x"], late[0][0]["input_x"])
    np.testing.assert_array_equal(augmented[3][1], plain[3][1])        # labels unchanged
    assert not np.array_equal(augmented[3][0]["input_x"], plain[3][0]["input_x"])


def test_the_study_cli_hands_train_its_hooks(tmp_path, monkeypatch):
    """NOTES.md's command: the study's train.py is train.py's flags with the
    study's hooks (its name, for config.json, and the transform); the run
    itself is the core's, tested there, and a resume under another name is
    refused (tests/test_training.py, the input-loss seam)."""
    from epi_orm_keras import training
    from experiments.symmetric_augmentation import train as study

    seen = {}

    def fake_train(cfg, **kwargs):
        seen.update(cfg=cfg, **kwargs)
        return {"step": 2, "best_badpix": None, "interrupted": False}

    monkeypatch.setattr(training, "train", fake_train)
    assert study.main(["--run-dir", str(tmp_path / "run"), "--data-dir", str(tmp_path),
                       "--steps", "2", "--filters", "4"]) == 0
    hooks = seen["hooks"]
    assert hooks.name == "symmetric_augmentation" and hooks.transform is symmetric_copies
    assert hooks.input_loss is None
    assert seen["cfg"].total_steps == 2 and seen["cfg"].model.filters == 4
