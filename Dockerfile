# flightctl on a companion computer (or a CI box): `docker run --network host flightctl design gains/hexa960.toml`
FROM python:3.11-slim
WORKDIR /opt/flightctl
COPY pyproject.toml README.md ./
COPY flightctl ./flightctl
COPY sitl ./sitl
COPY gains ./gains
RUN pip install --no-cache-dir . && useradd --create-home --uid 1000 pilot
USER pilot
ENTRYPOINT ["flightctl"]
CMD ["--help"]
