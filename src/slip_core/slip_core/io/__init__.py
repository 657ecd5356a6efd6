"""Input and output of runs: MCAP bags (write, read, info) and launching the node processes."""
