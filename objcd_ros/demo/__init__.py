"""The demo (``scripts/demo``, ``python -m objcd_ros.demo.demo``): ``bags`` builds the
demo map and drive bags, ``demo`` plays the drive into a live change_node, records its
outputs and writes the change report."""
