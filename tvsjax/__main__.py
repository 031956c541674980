import sys

from tvsjax.cli import main

sys.exit(main())
