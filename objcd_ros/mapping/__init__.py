"""The object map (rclpy-free): physical landmarks in 3D from posed survey keyframes,
visibility-aware evidence from drives, one decision per object, a SQLite store.

Modules: ``geometry`` (projection, triangulation), ``tracks`` (detections over views into
objects), ``visibility``, ``observe`` (one live frame: association and evidence),
``evidence`` (landmarks, counts, the decision), ``schema`` / ``store`` (MAP.db),
``build`` / ``update`` (``objcd map build|update``), ``export``, ``commands``;
``seams`` is the one module that imports the pipeline and bag readers. See docs/map.md.
"""
