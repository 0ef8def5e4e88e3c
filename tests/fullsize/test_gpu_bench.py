"""`meshup-nb bench gpu` without CUDA: one line saying so, then {"cuda": false}, exit status 0.

The CUDA path itself needs a GPU (run `meshup-nb bench gpu --json` on one); here CUDA is hidden so
that the test checks the same path on every machine."""
import json

import torch

from meshup_nb import cli


def test_gpu_bench_without_cuda_says_so_and_exits_0(monkeypatch, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert cli.main(["bench", "gpu", "--json"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2 and "no CUDA device" in lines[0]
    assert json.loads(lines[-1]) == {"cuda": False}
