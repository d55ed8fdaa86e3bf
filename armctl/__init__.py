"""armctl: a distributed control stack for small servo robot arms over Eclipse Zenoh."""
