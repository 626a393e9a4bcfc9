"""The zenoh nodes of a session: the unit drivers and their control channel, the
realigner after a missed trigger, processing, the recorder, replay and the live view."""
