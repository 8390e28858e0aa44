import sys

from starfusion.cli import main

sys.exit(main())
