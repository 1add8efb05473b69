# A zenoh router, two service replicas behind it, and an HTTP load balancer in front of them.
#
#   docker compose -f docker/compose.yaml up --build        (or podman-compose; scripts/stack_check.py)
#
# Host networking, every listener on 127.0.0.1 by default, each on its own port (all variables):
# zenoh clients connect to the router at tcp/127.0.0.1:${ROUTER_PORT}, client mode; HTTP clients go
# to the load balancer at 127.0.0.1:${LB_PORT}, which sends each request round robin to a replica
# that passes /readyz (replica-a on ${REPLICA_A_HTTP_PORT}, replica-b on ${REPLICA_B_HTTP_PORT}).
# Both replicas read the same configuration and share one volume: the graph cache (derived data,
# content-keyed, written atomically), the admin artifacts and the admin registrations (a scenario
# registered on one replica is served by both), so they answer identically; stopping one leaves the
# other answering every query. Where the official router and load balancer images cannot be pulled, ROUTER_IMAGE and
# LB_IMAGE name local ones: docker/router.Dockerfile (zenoh's router from the Python package, the
# same command line and configuration) and Debian's haproxy (scripts/stack_check.py builds both).

name: forethought

x-replica: &replica
  build:
    context: ..
    dockerfile: docker/Dockerfile
    args:
      BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
      WHEELHOUSE: ${WHEELHOUSE:-docker/wheelhouse}
  image: ${FORETHOUGHT_IMAGE:-forethought:latest}
  network_mode: host
  depends_on:
    - zenohd
  volumes:
    - forethought-home:/var/lib/forethought
  restart: ${REPLICA_RESTART:-unless-stopped}  # stack_check.py: "no", so a killed replica stays down

services:
  zenohd:
    image: ${ROUTER_IMAGE:-eclipse/zenoh:1.10.2}
    network_mode: host
    command: ["--config", "/etc/zenoh/zenohd.json5", "--listen", "tcp/${BIND_HOST:-127.0.0.1}:${ROUTER_PORT:-7447}"]
    volumes:
      - ./zenohd.json5:/etc/zenoh/zenohd.json5:ro
    restart: unless-stopped

  replica-a:
    <<: *replica
    environment:
      FORETHOUGHT_REPLICA_ID: replica-a
      FORETHOUGHT_REGISTRATIONS_DIR: /var/lib/forethought/registrations  # on the shared volume
      FORETHOUGHT_HTTP_HOST: ${BIND_HOST:-127.0.0.1}
      FORETHOUGHT_HTTP_PORT: ${REPLICA_A_HTTP_PORT:-8001}
      FORETHOUGHT_ZENOH_MODE: client
      FORETHOUGHT_ZENOH_CONNECT: '["tcp/127.0.0.1:${ROUTER_PORT:-7447}"]'

  replica-b:
    <<: *replica
    environment:
      FORETHOUGHT_REPLICA_ID: replica-b
      FORETHOUGHT_REGISTRATIONS_DIR: /var/lib/forethought/registrations  # on the shared volume
      FORETHOUGHT_HTTP_HOST: ${BIND_HOST:-127.0.0.1}
      FORETHOUGHT_HTTP_PORT: ${REPLICA_B_HTTP_PORT:-8002}
      FORETHOUGHT_ZENOH_MODE: client
      FORETHOUGHT_ZENOH_CONNECT: '["tcp/127.0.0.1:${ROUTER_PORT:-7447}"]'

  haproxy:
    image: ${LB_IMAGE:-haproxy:2.6}
    network_mode: host
    # The official image's entrypoint adds -W -db itself; Debian's haproxy needs them given.
    command: ["haproxy", "-W", "-db", "-f", "/usr/local/etc/haproxy/haproxy.cfg"]
    environment:
      LB_ADDRESS: ${BIND_HOST:-127.0.0.1}:${LB_PORT:-8000}
      REPLICA_A_ADDRESS: 127.0.0.1:${REPLICA_A_HTTP_PORT:-8001}
      REPLICA_B_ADDRESS: 127.0.0.1:${REPLICA_B_HTTP_PORT:-8002}
    volumes:
      - ./haproxy.cfg:/usr/local/etc/haproxy/haproxy.cfg:ro
      - ./haproxy-replica-lost.http:/usr/local/etc/haproxy/replica-lost.http:ro
    depends_on:
      - replica-a
      - replica-b
    restart: unless-stopped

volumes:
  forethought-home:
