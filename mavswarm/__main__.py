import sys

from mavswarm.cli import main

sys.exit(main())
