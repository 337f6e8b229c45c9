import sys

from nightday.cli import main

sys.exit(main())
