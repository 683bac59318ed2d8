"""``python -m rpca_torch``: the ``rpca-denoise`` command."""

from .cli import main

if __name__ == "__main__":  # importing the module (doc generators, pkgutil.walk_packages) runs nothing
    raise SystemExit(main())
