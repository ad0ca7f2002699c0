"""`tdem calibrate` end to end on the mini stalk: screening, path, CCD, optimisation, validation.

A reduced chain (three factors, runs stopped just past rupture) on real
simulations. The target is a rupture force inside what the mini segment can
reach; the checks are that the screening finds the bonded disk radius (the
paper's dominant factor, which sets every bond's area), that the optimiser's
solution lies in the design region and predicts the target, and that fresh
packings at that solution land near it.
"""
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TARGET_N = 3.8


def _prepare(tmp_path):
    studies = tmp_path / "studies"
    studies.mkdir()
    for src in sorted((ROOT / "doe" / "mini").glob("*.toml")):
        text = src.read_text()
        text = re.sub(r'^scene = ".*"$', f'scene = "{(ROOT / "scenes" / "orss_mini.toml").as_posix()}"', text,
                      flags=re.M)
        # the mini segment's 15 % drop comes near 5 mm at the centre (later for larger disks): the full 6 mm
        text = re.sub(r"^target = .*$", f"target = {TARGET_N}", text, flags=re.M)
        (studies / src.name).write_text(text)
    return studies


@pytest.mark.slow
def test_calibrate_chain_on_mini_scene(tmp_path):
    from tdem.doe.calibrate import calibrate

    studies = _prepare(tmp_path)
    res = calibrate([studies], TARGET_N, tmp_path / "cal", workers=2, progress=False, validate=2, alpha=0.1)
    assert "L" in res["screening"].significant
    best = res["solutions"][0]
    assert best.predicted == pytest.approx(TARGET_N, rel=0.02)
    # the solution lies inside the central composite's region (coded units)
    assert abs(best.coded).max() <= 2.0 + 1e-9
    val = res["validation"]
    assert not val.failed
    assert abs(val.mean - TARGET_N) < 0.3 * TARGET_N
    report = Path(res["report"])
    assert report.exists() and "N" in report.read_text()
    assert list((tmp_path / "cal").rglob("*.png"))
