import sys

from dronekt.pipeline.cli import main

sys.exit(main())
