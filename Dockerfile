# One image for every moirs service; docker-compose.yml picks the command.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /opt/moirs
COPY pyproject.toml README.md ./
COPY common ./common
COPY services ./services
COPY simulator ./simulator
COPY moirs ./moirs
RUN pip install .
COPY deploy/zenoh-client.json5 /etc/moirs/zenoh-client.json5
ENV ZENOH_CONFIG=/etc/moirs/zenoh-client.json5 MOIRS_ROBOT=arm
ENTRYPOINT ["moirs"]
CMD ["--help"]
