"""The ROS 2 bridge: moirs' topics in rmw_zenoh's wire format, on the same router.

- :mod:`.service`: ``moirs ros2`` (``main``, ``add_arguments``), the :class:`Ros2Bridge`;
- :mod:`.rmw`: a ROS 2 node on a Zenoh session (keys, attachment, liveliness tokens);
- :mod:`.interfaces`: message definitions, CDR and type hashes (rosbags' Jazzy typestore),
  and the shipped ``interfaces/<package>/msg/*.msg`` files;
- :mod:`.convert`: moirs messages <-> ROS 2 messages;
- :mod:`.frames`: link transforms and visual parts of a URDF (``/tf``, Foxglove).
"""
