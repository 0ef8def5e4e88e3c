# Conda users: `conda env create -f environment.yml && conda activate meshup-nb`.
# Kept in step with pyproject.toml by tests/test_packaging.py.
name: meshup-nb
channels:
  - pytorch
  - conda-forge
dependencies:
  - python>=3.11
  - pytorch>=2.1
  - numpy>=1.24
  - scipy>=1.10
  - trimesh>=4.0
  - igl>=2.5
  - pillow>=10.0
  - imageio>=2.31
  - imageio-ffmpeg>=0.4.9
  - matplotlib>=3.7
  - tqdm>=4.66
  - safetensors>=0.4
  - pip
  - pip:
      - diffusers>=0.27,<0.44
      - transformers>=5.0
      - tokenizers>=0.23
      - peft>=0.10,<0.23
      - huggingface_hub>=0.23
      - pygltflib>=1.16
      # notebooks (pyproject's [viz] extra)
      - pyvista[jupyter]>=0.49
      - trame-vtk>=2.11
      - ipywidgets>=8.0
      - anywidget>=0.9
      - ipython>=8.0
      - traitlets>=5.0
      - jupyterlab>=4.0
      - -e .
