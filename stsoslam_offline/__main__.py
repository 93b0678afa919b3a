import sys

from stsoslam_offline.cli import main

sys.exit(main())
