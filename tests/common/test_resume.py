"""Resume points (services/common/resume.py): one is always whole on disk, whenever the
writer is stopped (a crash, a second Ctrl-C), and a finished run leaves none behind."""

from __future__ import annotations

import json

import pytest
import torch

from services.common import resume as resume_module
from services.common.resume import read_resume_point, remove_resume_point, write_resume_point


def test_a_point_stopped_between_the_renames_is_read_from_beside(tmp_path, monkeypatch):
    resume = tmp_path / "resume"
    write_resume_point(resume, {"w": torch.ones(2)}, {"fingerprint": "f", "step": 3})
    renames = []
    real = type(resume).rename

    def stopped_after_the_first(self, target):
        renames.append(target)
        if len(renames) == 2:  # the new point into place: Ctrl-C came first
            raise KeyboardInterrupt
        return real(self, target)

    monkeypatch.setattr(type(resume), "rename", stopped_after_the_first)
    with pytest.raises(KeyboardInterrupt):
        write_resume_point(resume, {"w": torch.zeros(2)}, {"fingerprint": "f", "step": 6})
    monkeypatch.undo()
    assert not resume.exists() and (tmp_path / "resume.old" / "progress.json").exists()
    meta, tensors = read_resume_point(resume, "f")
    assert meta["step"] == 3 and torch.equal(tensors["w"], torch.ones(2))

    write_resume_point(resume, {"w": torch.zeros(2)}, {"fingerprint": "f", "step": 6})  # the next one goes on
    assert json.loads((resume / "progress.json").read_text())["step"] == 6
    assert not (tmp_path / "resume.old").exists() and not (tmp_path / "resume.tmp").exists()
    assert read_resume_point(resume, "f")[0]["step"] == 6
    remove_resume_point(resume)
    assert read_resume_point(resume, "f") is None and list(tmp_path.iterdir()) == []


def test_training_stopped_says_where(tmp_path):
    stopped = resume_module.TrainingStopped(7, 40, tmp_path / "resume", phase="unet")
    assert str(stopped) == f"stopped at step 7 of 40 (phase unet); resume point in {tmp_path / 'resume'}"
