import numpy as np
import pytest

from epi_orm_keras import metrics


def test_thresholds_strict_and_border():
    gt = np.zeros((40, 40), np.float64)
    disp = gt.copy()
    inner = (slice(15, 25), slice(15, 25))          # 10x10 = 100 evaluated pixels
    block = disp[inner]
    block.flat[0:4] = 0.0700001                     # just above 0.07
    block.flat[4:8] = 0.0699999                     # just below 0.07, above 0.03
    block.flat[8:10] = 0.0300001                    # above 0.03
    block.flat[10:12] = 0.03                        # exactly 0.03: not bad (strict >)
    block.flat[12:15] = 0.0100001                   # above 0.01 only
    disp[0, 0] = 100.0                              # inside the border: ignored
    disp[14, 20] = 100.0
    m = metrics.compute_metrics(disp, gt)
    assert m["pixels"] == 100
    assert m["badpix_0.07"] == pytest.approx(4.0)
    assert m["badpix_0.03"] == pytest.approx(10.0)
    assert m["badpix_0.01"] == pytest.approx(15.0)
    expected = 100 * (4 * 0.0700001 ** 2 + 4 * 0.0699999 ** 2 + 2 * 0.0300001 ** 2
                      + 2 * 0.03 ** 2 + 3 * 0.0100001 ** 2) / 100
    assert m["mse_x100"] == pytest.approx(expected, rel=1e-5)


def test_nan_and_inf_are_skipped():
    gt = np.zeros((32, 32))
    disp = np.zeros((32, 32))
    disp[15, 15] = np.nan
    disp[15, 16] = np.inf
    gt[16, 15] = -np.inf
    disp[16, 16] = 1.0
    m = metrics.compute_metrics(disp, gt, border=15)
    assert m["pixels"] == 1 and m["badpix_0.07"] == 100.0 and m["mse_x100"] == 100.0


def test_gt_against_itself(cotton):
    m = metrics.compute_metrics(cotton.gt_disp, cotton.gt_disp)
    assert m["badpix_0.07"] == 0.0 and m["mse_x100"] == 0.0 and m["pixels"] == 482 * 482
    shifted = cotton.gt_disp + 0.05
    m = metrics.compute_metrics(shifted, cotton.gt_disp)
    assert m["badpix_0.07"] == 0.0 and m["badpix_0.03"] == 100.0
    assert m["mse_x100"] == pytest.approx(0.25, rel=1e-4)


def test_mask_restricts_pixels():
    gt = np.zeros((40, 40))
    disp = np.zeros((40, 40))
    disp[20, 20] = 1
    mask = np.zeros((40, 40), bool)
    mask[20, 18:22] = True
    m = metrics.compute_metrics(disp, gt, mask=mask)
    assert m["pixels"] == 4 and m["badpix_0.07"] == 25.0
    with pytest.raises(ValueError, match=r"mask shape \(3, 3\) differs"):
        metrics.compute_metrics(disp, gt, mask=np.ones((3, 3), bool))


def test_metric_keys_have_one_home():
    from epi_orm_keras import metrics

    figures = metrics.summarise_errors(np.array([0.0, 0.1]))
    assert set(metrics.HCI_KEYS) | {"mae", "pixels"} == set(figures)
    assert metrics.METRIC_KEYS == ("mae", "badpix_0.07", "badpix_0.03", "badpix_0.01", "mse_x100")
