"""``python -m rpca_torch``: the ``rpca-denoise`` command."""

from .cli import main

raise SystemExit(main())
