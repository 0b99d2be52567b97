import sys

from errloop.cli.main import main

sys.exit(main())
