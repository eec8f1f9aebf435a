# flightctl on a companion computer (or a CI box). The image runs as the non-root user `pilot`
# in /data, a volume it owns: run folders (runs/<time>-<name>/) land there.
#   docker build -t flightctl .
#   docker run --rm -v flightctl-data:/data flightctl demo
#   docker run --rm --network host -v flightctl-data:/data flightctl fly --connect udpin://0.0.0.0:14540 ...
FROM python:3.11-slim
COPY pyproject.toml README.md /tmp/flightctl/
COPY flightctl /tmp/flightctl/flightctl
COPY sitl /tmp/flightctl/sitl
COPY gains /tmp/flightctl/gains
RUN pip install --no-cache-dir /tmp/flightctl && rm -rf /tmp/flightctl \
    && useradd --create-home --uid 1000 pilot \
    && mkdir /data && chown pilot:pilot /data
USER pilot
WORKDIR /data
VOLUME /data
ENTRYPOINT ["flightctl"]
CMD ["--help"]
