"""L3 bridges from facility control systems to the daemon: each is a daemon client in a process of its own."""
