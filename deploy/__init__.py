"""Deployment data shipped with tclfleet: systemd units (``systemd/``), Zenoh configs (``zenoh/``),
``certs-openssl.sh`` and ``README.md``. Code lives in :mod:`tclfleet.deploy`."""
