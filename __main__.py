import sys

from safecontract.cli import main

sys.exit(main())
