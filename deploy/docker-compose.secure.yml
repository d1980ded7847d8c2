# The cluster of docker-compose.yml in the secure profile (deploy/secure/): every link is
# mutual TLS with a user name and password, and the router's access control says who
# may publish what. The router's Zenoh port is TLS only; it runs no REST plugin (HTTP
# would bypass access control); dashboards connect through Zenoh with the dashboard
# identity, which can read and cannot write.
#
#   deploy/build-images.sh                                   # the polyc:latest image
#   deploy/secure/make-certs.sh "$PWD/deploy/secure/out"     # CA, keys, passwords, configs
#   export POLYC_SECURE_DIR="$PWD/deploy/secure/out"         # absolute
#   docker-compose -f deploy/docker-compose.secure.yml up -d --scale actor=2
#   python3 examples/dashboard.py --zenoh-config "$POLYC_SECURE_DIR/dashboard/zenoh.json5" \
#       --connect tls/127.0.0.1:7447 --until-certificate
#   docker-compose -f deploy/docker-compose.secure.yml down  # keeps the runs volume
#
# Each service mounts only its own role's directory, OUT_DIR/<role>/ (its key, its
# password, the CA certificate, its Zenoh config), read-only and at the same absolute
# path as on the host, because make-certs.sh writes absolute paths into the configs.
# Settings: those of docker-compose.yml (POLYC_RUN, POLYC_BATCH_SIZE, …), and
#   POLYC_SECURE_DIR              make-certs.sh's OUT_DIR, absolute (required)
#   POLYC_HOST_IP, POLYC_ZENOH_PORT   where the router's TLS port is published (127.0.0.1, 7447)
version: "3.7"

x-polyc: &polyc
  image: ${POLYC_IMAGE:-polyc}:${POLYC_TAG:-latest}
  networks: [polyc]
  restart: unless-stopped
  environment:
    RUST_LOG: ${RUST_LOG:-info,zenoh=warn}

services:
  router:
    <<: *polyc
    command:
      - router
      - --zenoh-config=${POLYC_SECURE_DIR:?set POLYC_SECURE_DIR to the absolute OUT_DIR of deploy/secure/make-certs.sh}/router/zenoh.json5
      - --rest-http-port=none
    volumes:
      - ${POLYC_SECURE_DIR}/router:${POLYC_SECURE_DIR}/router:ro
    ports:
      - "${POLYC_HOST_IP:-127.0.0.1}:${POLYC_ZENOH_PORT:-7447}:7447"

  learner:
    <<: *polyc
    command:
      - learner
      - --run=${POLYC_RUN:-pendulum}
      - --env=${POLYC_ENV:-pendulum}
      - --seed=${POLYC_SEED:-0}
      - --batch-size=${POLYC_BATCH_SIZE:-auto}
      - --checkpoint-every=${POLYC_CHECKPOINT_EVERY:-auto}
      - --runs-dir=/runs
      - --resume
      - --zenoh-config=${POLYC_SECURE_DIR}/learner/zenoh.json5
    volumes:
      - runs:/runs
      - ${POLYC_SECURE_DIR}/learner:${POLYC_SECURE_DIR}/learner:ro
    stop_grace_period: 30s
    depends_on: [router]

  certifier:
    <<: *polyc
    command:
      - certifier
      - --run=${POLYC_RUN:-pendulum}
      - --env=${POLYC_ENV:-pendulum}
      - --grid=${POLYC_CERT_GRID:-auto}
      - --mc-trials=${POLYC_MC_TRIALS:-1000}
      - --sound-time-limit-s=${POLYC_SOUND_TIME_LIMIT_S:-600}
      - --runs-dir=/runs
      - --zenoh-config=${POLYC_SECURE_DIR}/certifier/zenoh.json5
    volumes:
      - runs:/runs
      - ${POLYC_SECURE_DIR}/certifier:${POLYC_SECURE_DIR}/certifier:ro
    depends_on: [router]

  actor:
    <<: *polyc
    command:
      - actor
      - --run=${POLYC_RUN:-pendulum}
      - --env=${POLYC_ENV:-pendulum}
      - --n-envs=${POLYC_N_ENVS:-2}
      - --n-steps=${POLYC_N_STEPS:-1024}
      - --zenoh-config=${POLYC_SECURE_DIR}/actor/zenoh.json5
    volumes:
      - ${POLYC_SECURE_DIR}/actor:${POLYC_SECURE_DIR}/actor:ro
    depends_on: [router]

networks:
  polyc: {}

volumes:
  runs: {}
