# Prefect deployments of clusterte. `prefect deploy --all` registers them with the work pool
# below; `clusterte schedule CONFIG --serve` does the same without a work pool (see README).
name: clusterte
prefect-version: 3.9.4

pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $CLUSTERTE_HOME }}"

deployments:
  - name: recluster-quick
    description: Re-cluster the quick experience archive every hour (Dirichlet process, Gibbs sampling).
    entrypoint: flows/recluster.py:recluster
    parameters:
      config_path: configs/quick.yaml
    schedules:
      - cron: "0 * * * *"   # clustering.schedule_cron of configs/quick.yaml
        timezone: UTC
    concurrency_limit:
      limit: 1
      collision_strategy: ENQUEUE
    tags: [clusterte, quick]
    work_pool:
      name: clusterte-pool
      work_queue_name: default
