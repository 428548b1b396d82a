import sys

from liplab.cli import main

sys.exit(main())
