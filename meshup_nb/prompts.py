"""Prompt text shared by every denoiser (hub models and the bundled one)."""

PROMPT_SUFFIX = ", a 3d rendering"  # official MeshUp code appends it to every target prompt
