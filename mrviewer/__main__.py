"""``python -m mrviewer``: owns nothing but the call of :func:`mrviewer.cli.main`."""
import sys

from .cli import main

sys.exit(main())
