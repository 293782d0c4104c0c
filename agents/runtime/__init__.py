"""What every agent shares: typed config loading, the Zenoh session, liveliness, params, shutdown."""
