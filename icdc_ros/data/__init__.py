"""Data layer (no rclpy): 4Seasons reader (``fourseasons``), importer (``importer``), bag IO (``bagio``),
synthetic scenes (``synth``), bag summaries (``summary``). Import the submodules directly; this file
stays empty so that ``import icdc_ros.data`` pulls in nothing heavy."""
