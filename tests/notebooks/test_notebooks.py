"""Every notebook runs top to bottom, headless, on the bundled model with the small settings
(MESHUP_NB_SMALL=1), in a fresh kernel whose working folder is a temporary directory.

Each notebook also writes a PNG of its main view; the test checks it shows something and copies
it to $MESHUP_NB_DOC_SCREENSHOTS when set (docs/screenshots/ to refresh the ones people look at).
Those runs use the model's default settings instead of the small ones, since the pictures people
look at should show real results (about half an hour on 2 cores).
(`pytest --nbmake notebooks/` runs them as well, with whatever MESHUP_NB_SMALL the shell has.)
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))
# screenshots are written only where asked, so a test run never changes tracked files; refresh
# the ones in the repository with MESHUP_NB_DOC_SCREENSHOTS=docs/screenshots python -m pytest tests/notebooks
SCREENSHOTS = Path(os.environ["MESHUP_NB_DOC_SCREENSHOTS"]) if os.environ.get("MESHUP_NB_DOC_SCREENSHOTS") else None


def test_the_seven_notebooks_are_there():
    assert [p.stem for p in NOTEBOOKS] == [
        "01_quickstart", "02_blending", "03_local_control", "04_image_and_mesh_concepts", "05_blend_space",
        "06_painted_weights", "07_blend_field"]


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs_headless(path, tmp_path, monkeypatch):
    import nbformat
    from nbclient import NotebookClient
    from PIL import Image

    shots = tmp_path / "shots"
    shots.mkdir()
    # the kernel inherits this process's environment
    if SCREENSHOTS is None:
        monkeypatch.setenv("MESHUP_NB_SMALL", "1")
    else:
        monkeypatch.delenv("MESHUP_NB_SMALL", raising=False)
    monkeypatch.setenv("MESHUP_NB_SCREENSHOTS", str(shots))
    monkeypatch.setenv("MESHUP_NB_VIEWER", "static")  # headless: PNG output, no trame server
    monkeypatch.setenv("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    monkeypatch.delenv("JPY_SESSION_NAME", raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", os.environ.get("OMP_NUM_THREADS", "1"))
    book = nbformat.read(path, as_version=4)
    # a cell of the default-settings runs (05's keyframes) takes longer than a test's usual bound
    client = NotebookClient(book, timeout=600 if SCREENSHOTS is None else None, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # raises CellExecutionError with the failing cell and its traceback

    outputs = [o for c in book.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert any("image/png" in o.get("data", {}) for o in outputs), "the notebook shows no image"
    shot = shots / f"{path.stem}.png"
    assert shot.is_file(), f"{path.name} wrote no screenshot of its main view"
    pixels = np.asarray(Image.open(shot).convert("RGB")).astype(int)
    background = pixels[0, 0]
    assert (np.abs(pixels - background).sum(axis=2) > 30).mean() > 0.02, "the main view is blank"
    if SCREENSHOTS is not None:
        SCREENSHOTS.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(shot, SCREENSHOTS / shot.name)
