"""Recording I/O: ROS1 bags, ROS2 bags (sqlite3, mcap) and bare MCAP files to numeric series
and back.

* :mod:`.sources` — format detection, file info, one message source per format (rosbags, the
  mcap library where rosbags refuses a file);
* :mod:`.rawsource` + :mod:`.bulk` — the fast path: raw message bytes streamed chunk by chunk,
  decoded many at a time by compiled loops;
* :mod:`.decode` — messages to numbers (a decoder per kind of stream) and their cleaning;
* :mod:`.tf` — ``/tf`` edges and chains;
* :mod:`.reader` — :func:`~.reader.read_streams`: the requested streams in one pass;
* :mod:`.topics` — :func:`~.topics.list_topics`: what a recording holds;
* :mod:`.align` — series on the filter's tick clock;
* :mod:`.writer` — series back into recordings, written whole (:mod:`.atomic`).
"""
