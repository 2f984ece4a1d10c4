"""The MAVLink link itself, shared by the vehicle (``sim``) and the companion: ``.tlog`` writing and
MAVLink 2 signing keys. Imports neither side."""
