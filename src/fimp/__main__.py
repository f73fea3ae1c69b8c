import sys

from fimp.cli import main

sys.exit(main())
