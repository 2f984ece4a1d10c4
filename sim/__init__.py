"""The vehicle side: a JSBSim point mass that behaves as a PX4 does towards its companion and its ground
stations, and the runner of headless missions (``dualnav-sim``). It never imports ``companion``: truth
reaches the companion only through MAVLink."""
