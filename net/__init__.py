"""Communication graph theory (``net.graph``) and the network emulator process."""
