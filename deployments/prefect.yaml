# Deployments of actvla on a local process work pool (see deployments/README.md).
# Deploy from the repository root: `make deploy` (= deployments/deploy.sh). With no `pull`
# section, Prefect records the deploying directory as each run's working directory, so a
# worker on this machine imports the flows from this checkout and relative workspaces
# resolve against it.
name: actvla
prefect-version: 3.9.4

build: null
push: null

definitions:
  work_pool: &process_pool
    name: actvla-process  # the same name as ACTVLA_WORK_POOL in deployments/env.sh
    work_queue_name: default
    job_variables: {}

deployments:
  # the whole factory, one deployment per preset (schemas/pipeline.py: PRESETS)
  - name: smoke
    description: "act-pipeline, preset smoke: the cheapest real run (CI, minutes)"
    entrypoint: flows/pipeline.py:act_pipeline
    tags: [actvla, pipeline, smoke]
    parameters:
      config: {preset: smoke}
    work_pool: *process_pool
  - name: default
    description: "act-pipeline, preset default: the embedded default behind `make demo`"
    entrypoint: flows/pipeline.py:act_pipeline
    tags: [actvla, pipeline]
    parameters:
      config: {preset: default}
    work_pool: *process_pool
  - name: paper
    description: "act-pipeline, preset paper: the paper's scale and protocol"
    entrypoint: flows/pipeline.py:act_pipeline
    tags: [actvla, pipeline, paper]
    parameters:
      config: {preset: paper}
    work_pool: *process_pool

  # the headline comparison: every arm, two training seeds, held-out scenes (schemas/headline.py: PRESETS)
  - name: paper
    description: "act-headline, preset paper: the clean headline (hours on 2 cores); results in <workspace>/headline/"
    entrypoint: flows/headline.py:act_headline
    tags: [actvla, headline, paper]
    parameters:
      config: {preset: paper}
    work_pool: *process_pool
  - name: smoke
    description: "act-headline, preset smoke: every arm on one composition with the scripted driver (minutes)"
    entrypoint: flows/headline.py:act_headline
    tags: [actvla, headline, smoke]
    parameters:
      config: {preset: smoke}
    work_pool: *process_pool
  - name: camera
    description: "act-headline, preset camera: the same comparison for the camera-only VLA, camera-compatible strategies only (hours)"
    entrypoint: flows/headline.py:act_headline
    tags: [actvla, headline, camera]
    parameters:
      config: {preset: camera}
    work_pool: *process_pool

  # one deployment per stage, in pipeline order
  - name: default
    description: "originals stage: scripted demonstrations of libero_goal's supported tasks (override cfg.suite for another)"
    entrypoint: flows/originals.py:originals
    tags: [actvla, stage]
    parameters:
      cfg: {suite: libero_goal}
    work_pool: *process_pool
  - name: default
    description: "compose stage: re-pair base tasks into composed tasks (BDDL files + compositions rows)"
    entrypoint: flows/compose.py:compose_flow
    tags: [actvla, stage]
    work_pool: *process_pool
  - name: default
    description: "train stage: behaviour cloning on the workspace's original datasets (cfg.origins adds 'synthetic')"
    entrypoint: flows/train.py:train_flow
    tags: [actvla, stage]
    work_pool: *process_pool
  - name: default
    description: "evaluate stage: LIBERO protocol on the base and OOD suites, newest checkpoint"
    entrypoint: flows/train.py:evaluate_flow
    tags: [actvla, stage]
    parameters:
      workspace: workspace
      cfg: {suites: [libero_goal, libero_spatial, libero_goal_ood, libero_spatial_ood]}
    work_pool: *process_pool
  - name: default
    description: "latents stage: mean text latents of the newest checkpoint for the base tasks of every valid composition"
    entrypoint: flows/latents.py:latents_flow
    tags: [actvla, stage]
    parameters:
      workspace: workspace
    work_pool: *process_pool
  - name: default
    description: "synthesize stage: steered rollouts of libero_goal_ood's compositions up to parity, newest checkpoint; shards on local processes (runner: {kind: dask, address: tcp://...} for a Dask cluster)"
    entrypoint: flows/synthesize.py:synthesize_flow
    tags: [actvla, stage]
    parameters:
      workspace: workspace
      stage: {ood_suites: [libero_goal_ood]}
      runner: {kind: processes}
    work_pool: *process_pool
