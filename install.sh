#!/usr/bin/env bash
# One-command install into the current Python environment (for a venv:
#   python -m venv .venv && . .venv/bin/activate && bash install.sh).
# torch is installed first and pinned, so that pip takes the CPU build on this disk instead of
# pulling a multi-GB CUDA build through another package's dependency.
# GPU users: install the CUDA torch of your choice first, then `MESHUP_TORCH=none bash install.sh`.
set -euo pipefail
cd "$(dirname "$0")"
if [ "${MESHUP_TORCH:-torch==2.13.0}" != "none" ]; then
    python -m pip install "${MESHUP_TORCH:-torch==2.13.0}"
fi
python -m pip install -e ".[dev]"
# The end-to-end notebook test drives Debian's Chromium through Playwright (a browser download does
# not work offline). Installed when missing and apt-get is usable; MESHUP_BROWSER=none skips it.
if [ "${MESHUP_BROWSER:-auto}" != "none" ] && ! command -v chromium >/dev/null 2>&1 \
        && command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium
fi
# CHOLMOD (optional, faster Poisson factorisations than SuperLU) needs Debian's SuiteSparse headers to
# build scikit-sparse. Installed when apt-get is usable; a failure leaves the SuperLU backend, which
# needs nothing. MESHUP_CHOLMOD=none skips it.
if [ "${MESHUP_CHOLMOD:-auto}" != "none" ] && command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    if [ ! -e /usr/include/suitesparse/cholmod.h ]; then
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libsuitesparse-dev \
            || echo "install.sh: libsuitesparse-dev not installed; PoissonSolver uses SuperLU"
    fi
    if [ -e /usr/include/suitesparse/cholmod.h ]; then
        python -m pip install -e ".[cholmod]" || echo "install.sh: scikit-sparse did not build; PoissonSolver uses SuperLU"
    fi
fi
