# lidar-ips gateway image: the Python package and its command line.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md LICENSE ./
COPY server ./server
RUN pip install --no-cache-dir .
ENTRYPOINT ["lidar-ips"]
CMD ["--help"]
