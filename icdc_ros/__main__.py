import sys

from icdc_ros.cli import main

sys.exit(main())
