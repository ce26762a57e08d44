import sys

from keydance.cli.app import main

sys.exit(main())
