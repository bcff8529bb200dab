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
RUN pip install --no-cache-dir --no-deps .
ENTRYPOINT ["lidar-ips"]
CMD ["--help"]
