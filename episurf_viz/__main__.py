import sys

from episurf_viz.cli import main

sys.exit(main())
