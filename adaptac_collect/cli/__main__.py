import sys

from adaptac_collect.cli.main import main

sys.exit(main())
