"""Deployment of a tclfleet fleet: certificates, Zenoh router/client configs with TLS, user/password
authentication and ACL, systemd units, and an installer (``tclfleet deploy``).

See ``deploy/README.md`` for the walk-through, the config reference and the security model.
"""
