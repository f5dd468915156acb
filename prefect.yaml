# Deployment of the annotate flow. `bash scripts/stack_up.sh` creates the work pool and deploys
# this from the repository root (ANTHROTAP_HOME); then:
#   .venv/bin/prefect deployment run annotate/letsdance --watch
#   .venv/bin/prefect deployment run annotate/letsdance -p params='{"letsdance_root": "/data/letsdance"}'
name: anthrotap
prefect-version: 3.9.4

build: null
push: null
pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $ANTHROTAP_HOME }}"

deployments:
  - name: letsdance
    description: Annotate a Let's Dance root (default - the bundled Sports2D sample laid out like one).
    entrypoint: flows/annotate.py:annotate
    tags: [anthrotap]
    work_pool:
      name: anthrotap-local
      work_queue_name: default
    parameters:
      params:
        letsdance_root: data/letsdance_sample
        # the sample is cut from a 30 fps clip; real Let's Dance frames: leave out (10 fps, as AnthroTAP reads them)
        letsdance_fps: 30
        output_root: outputs/letsdance
        cache_root: .cache/stages
