# A cluster that trains for ever: no early stop at "solved", no step budget; the
# learner publishes weights and checkpoints and the certifier certifies them until the
# cluster is stopped. Use it on top of the main file:
#
#   docker-compose -f deploy/docker-compose.yml -f deploy/docker-compose.forever.yml up -d
version: "3.7"

services:
  learner:
    command:
      - learner
      - --run=${POLYC_RUN:-pendulum}
      - --env=${POLYC_ENV:-pendulum}
      - --seed=${POLYC_SEED:-0}
      - --batch-size=${POLYC_BATCH_SIZE:-auto}
      - --checkpoint-every=${POLYC_CHECKPOINT_EVERY:-auto}
      - --no-early-stop
      - --max-env-steps=0
      - --runs-dir=/runs
      - --resume
      - --zenoh-config=/etc/polyc/zenoh.json5
