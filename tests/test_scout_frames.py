"""Scout training frames: split by field, their own area floor, a dataset the checker passes."""

from __future__ import annotations

import pytest

from aqr_field.cli import main
from aqr_field.dataset.check import check_dataset
from aqr_field.dataset.layout import read_index
from aqr_field.dataset.scout_frames import SCOUT_MIN_AREA_FRAC, generate_scout_frames, val_fields


def test_val_fields_hold_out_whole_fields():
    assert val_fields(10, 0.2) == [8, 9]
    assert val_fields(2, 0.2) == [1]  # at least one field each side
    assert val_fields(1, 0.2) == []


def test_generated_frames_are_split_by_field_and_keep_small_boxes(tmp_path):
    out = tmp_path / "scout"
    summary = generate_scout_frames(out, 3, frames_per_field=3, seed=5, width_px=320,
                                    height_px=180)
    records = read_index(out)
    assert len(records) == 9
    split_of_field = {}
    for r in records:
        split_of_field.setdefault(r["mission"], set()).add(r["split"])
        assert r["source"] == "scout" and r["split_by"] == "caller"
        assert 13.4 <= r["pose"]["up_m"] <= 16.6
    assert split_of_field == {"generated-field0000": {"train"}, "generated-field0001": {"train"},
                              "generated-field0002": {"val"}}
    areas = [b[3] * b[4] for r in records for b in r["boxes"]]
    assert min(areas) >= SCOUT_MIN_AREA_FRAC
    # the capture frames' 0.5 % floor would have dropped these (dead plants among them)
    assert sum(a < 0.005 for a in areas) > 0
    assert summary["frames"] == {"train": 6, "val": 3}
    problems, _ = check_dataset(out)
    assert problems == []


def test_generate_refuses_a_non_empty_out_with_one_line(tmp_path, capsys):
    (tmp_path / "x").write_text("keep me")
    assert main(["dataset", "generate", "--fields", "1", "--out", str(tmp_path), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --out:") and "\n" not in err
    assert (tmp_path / "x").read_text() == "keep me"


@pytest.mark.parametrize("flag", [["--fields", "0"], ["--altitude", "-3"]])
def test_generate_refuses_bad_flags(tmp_path, flag):
    args = ["dataset", "generate", "--fields", "1", "--out", str(tmp_path / "o"), *flag]
    with pytest.raises(SystemExit) as exit_:
        main(args)
    assert exit_.value.code == 2
    assert not (tmp_path / "o").exists()
