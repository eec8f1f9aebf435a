# flightctl on a companion computer (or a CI box). The image runs as the non-root user `pilot`
# in /data, a volume it owns: run folders (runs/<time>-<name>/) land there.
#   docker build -t flightctl .
#   docker run --rm -v flightctl-data:/data flightctl demo
#   docker run --rm --network host -v flightctl-data:/data flightctl fly --connect udpin://0.0.0.0:14540 ...
#   a flight controller on a serial port: add --device /dev/ttyACM0 (pilot is in the dialout group)
#
# The COPY lines into /tmp/flightctl/ are exactly what the package is built from:
# tests/install/test_fresh_install.py parses them and builds its wheel from those paths only (there
# is no Docker engine on the development machines), so a folder pyproject.toml needs and this file
# forgets fails that test.
FROM python:3.11-slim
COPY pyproject.toml README.md LICENSE /tmp/flightctl/
COPY flightctl /tmp/flightctl/flightctl
COPY sitl /tmp/flightctl/sitl
COPY gains /tmp/flightctl/gains
COPY faults /tmp/flightctl/faults
# dialout: the group that owns /dev/ttyACM*, /dev/ttyUSB*, /dev/ttyAMA* on Debian, so pilot can open
# the flight controller's serial port without root
RUN pip install --no-cache-dir /tmp/flightctl && rm -rf /tmp/flightctl \
    && useradd --create-home --uid 1000 --groups dialout pilot \
    && mkdir /data && chown pilot:pilot /data
USER pilot
WORKDIR /data
VOLUME /data
ENTRYPOINT ["flightctl"]
CMD ["--help"]
