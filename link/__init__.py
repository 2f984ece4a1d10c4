"""The MAVLink link itself, shared by the vehicle (``sim``) and the companion: ``.tlog`` writing,
MAVLink 2 signing keys and the diagnostics' codes. Imports neither side."""
