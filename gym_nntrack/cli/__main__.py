import sys

from gym_nntrack.cli import main

sys.exit(main())
