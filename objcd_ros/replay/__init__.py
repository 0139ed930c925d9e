"""Offline bag replay (no rclpy): ``offline`` runs a recorded drive through the change
pipeline into a bag of the node's outputs and a change report; ``commands`` registers
``objcd replay``, ``report``, ``play`` and ``record`` (play / record are ``ros.rosio``)."""
