site_name: ttrs_jax
site_description: Differentiable, batched dynamics of the 3-TTRS parallel robot in JAX
docs_dir: docs
site_dir: site
strict: true
hooks:
  - docs/hooks.py
exclude_docs: |
  hooks.py
theme:
  name: material
  font: false  # no web fonts: the site builds and reads offline
  features: [navigation.sections, content.code.copy]
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            show_source: false
            members_order: source
            show_root_heading: true
            show_signature_annotations: true
            separate_signature: true
            heading_level: 2
            filters: ["!^_"]
nav:
  - Home: index.md
  - User guide:
      - Conventions and the robot file: guide/conventions.md
      - Simulation: guide/simulate.md
      - Identification: guide/identification.md
      - Batch evaluation: guide/batch.md
      - Trajectory optimisation: guide/trajopt.md
      - Use the model in a controller: guide/export.md
      - Past one machine (Dask): guide/distributed.md
      - Bad input: guide/bad_input.md
  - How it is verified: verification.md
  - The model: model.md
  - Section 4 reproduced: section4_results.md
  - Benchmarks: benchmarks.md
  - API:
      - Overview: api/index.md
      - ttrs_jax:
          - Robot description and robot file: api/ttrs_jax.robot.md
          - Kinematics (eq. 1-7): api/ttrs_jax.kinematics.md
          - Closure, A_kj, forward kinematics (eq. 5): api/ttrs_jax.closure.md
          - Lumped masses (eq. 8-10): api/ttrs_jax.lumped.md
          - Multipliers and actuator forces (eq. 9-13): api/ttrs_jax.dynamics.md
          - Continuous-mass model: api/ttrs_jax.rigid_bodies.md
          - Mass and friction parameters: api/ttrs_jax.parameters.md
          - Rotations: api/ttrs_jax.rotations.md
          - Trajectories: api/ttrs_jax.trajectories.md
          - Forward simulation: api/ttrs_jax.simulation.md
          - Closed-form structure-of-arrays dynamics: api/ttrs_jax.fast_dynamics.md
          - Closed-form joint-space dynamics: api/ttrs_jax.fast_joint_space.md
          - Batch evaluation: api/ttrs_jax.batch.md
          - Trajectory metrics: api/ttrs_jax.trajectory_metrics.md
          - Workspace checks: api/ttrs_jax.workspace.md
          - File input/output: api/ttrs_jax.io.md
          - Errors: api/ttrs_jax.errors.md
          - Shared names and checks: api/ttrs_jax.checks.md
          - Plotting: api/ttrs_jax.plotting.md
          - C code export: api/ttrs_jax.export.md
          - Distributed batches and sweeps (Dask): api/ttrs_jax.distributed.md
          - Drawings of the robot: api/ttrs_jax.drawing.md
          - Interrupts: api/ttrs_jax.interrupts.md
          - Sane-range limits: api/ttrs_jax.limits.md
          - Compilation cache: api/ttrs_jax.compile_cache.md
      - identification:
          - Motion logs: api/identification.log.md
          - Filtering: api/identification.filtering.md
          - Regressor: api/identification.regressor.md
          - Estimation: api/identification.estimate.md
          - Pipeline: api/identification.pipeline.md
          - Payload inertia: api/identification.payload_inertia.md
          - Report: api/identification.report.md
          - Synthetic logs: api/identification.synthetic.md
          - Jitter, gaps and segments: api/identification.segments.md
          - Force-sensor offsets: api/identification.offsets.md
          - Robust fit: api/identification.robust.md
          - Several logs: api/identification.multilog.md
          - Motor currents: api/identification.currents.md
          - Known added payload: api/identification.known_payload.md
          - Row blocks of long logs: api/identification.rowblocks.md
      - trajopt:
          - Paths: api/trajopt.paths.md
          - Path dynamics: api/trajopt.path_dynamics.md
          - Time scaling (IPOPT): api/trajopt.timing.md
          - Sampling: api/trajopt.sampling.md
          - Free trajectories: api/trajopt.free.md
          - Exciting trajectories: api/trajopt.excitation.md
          - Plotting: api/trajopt.plotting.md
          - Time scaling by reachability (TOPP-RA): api/trajopt.reachability.md
          - Time scaling of many paths: api/trajopt.batch_timing.md
          - Spline NLP: api/trajopt.spline_nlp.md
