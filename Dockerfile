# lidar-ips gateway image: the Python package and its command line, with exactly the locked
# runtime dependencies (requirements/runtime.txt, hashes checked; refreshed by `make lock`).
FROM python:3.11-slim
WORKDIR /app
COPY requirements/runtime.txt requirements/runtime.txt
RUN pip install --no-cache-dir --require-hashes --no-deps -r requirements/runtime.txt
COPY pyproject.toml README.md LICENSE ./
COPY server ./server
# server/lidar_ips/storage/migrations links to migrations/: pip copies the files through it.
COPY migrations ./migrations
# server/lidar_ips/web links to web/ (the floor-plan page), likewise.
COPY web ./web
RUN pip install --no-cache-dir --no-deps . && useradd --system --create-home lidar \
    && mkdir -p /data && chown lidar /data
USER lidar
# The engine's compiled kernels, into the user's cache folder in the image, so a node's
# first revolution does not pay the compilation (docs/deployment.md, Compiled kernels).
RUN lidar-ips warmup
# In a container the gateway listens on every interface of the container's own network;
# publish the port on the host's loopback (docker-compose.yml) or behind a TLS proxy.
ENV LIDAR_IPS_HOST=0.0.0.0 LIDAR_IPS_PORT=8000 LIDAR_IPS_DATA_DIR=/data
EXPOSE 8000
VOLUME ["/data"]
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2).status != 200)"]
ENTRYPOINT ["lidar-ips"]
CMD ["serve"]
