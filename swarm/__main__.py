"""`python -m swarm`, the same as the `swarm` command (where no script is installed on the PATH)."""

import sys

from swarm.entry import main

sys.exit(main())
