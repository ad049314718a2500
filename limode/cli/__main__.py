import sys

from limode.cli import main

sys.exit(main())
