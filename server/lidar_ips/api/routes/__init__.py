"""One router per resource (mounted under ``/api/v1`` by :func:`lidar_ips.api.app.create_app`)."""
