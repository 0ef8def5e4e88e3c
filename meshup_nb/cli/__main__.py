"""``python -m meshup_nb.cli``: the meshup-nb command."""
import sys

from meshup_nb.cli import main

sys.exit(main())
