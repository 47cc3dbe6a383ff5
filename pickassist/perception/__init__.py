"""Perception cores (no Zenoh): hand tracker, obstacle measurement, task-constrained grasps.

Each core turns decoded camera frames (:mod:`pickassist.perception.frames`) into one bus
message; ``services/tracker``, ``services/obstacle`` and ``services/grasp`` wire them to
the bus (Qian et al., sections 3 and 5.3: the cell's two Kinects, the KCF hand tracker,
the obstacle detector and TC-GPD).  :mod:`pickassist.perception.lift` runs the physics
lift trials that check the grasps.
"""

TRUSTED_HAND_CONFIDENCE = 0.3
"""A ``hands/*`` sample at or above this confidence measures the hand; one below it does
not (the glove mostly hidden, or a measurement the tracker's motion gate refused, which it
caps at ``TrackerConfig.gated_confidence``).  The predictor leaves such samples out of the
observation and the executor keeps the hand's last trusted position in their place."""
