import sys

from openmocap.cli import main

sys.exit(main())
