import sys

from keydance.cli import main

sys.exit(main())
