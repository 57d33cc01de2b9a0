"""Communication graph theory (``nhfleet.net.graph``) and the network emulator process."""
