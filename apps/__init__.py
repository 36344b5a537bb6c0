"""The entry points on top of the core and the service: the ``tubewatch`` command, the demo,
the mover's stream client and the comparison picture."""
