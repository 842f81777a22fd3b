apiVersion: v2
name: grasp-server
description: >-
  The grasp planning gRPC service (grasp.v1.GraspPlanner) for bin-picking cells with
  customised fingertips: Deployment, Services for proxy and client-side balancing,
  gripper catalogue, autoscaling, disruption budget, and optional Prometheus and Grafana
  integration.
type: application
# The chart's own version; bump on any change to the templates or values.
version: 0.1.0
# The grasp-server release the chart deploys by default (the image tag).
appVersion: "0.1.0"
# gRPC probes are GA from 1.27.
kubeVersion: ">=1.27.0-0"
keywords:
  - grpc
  - robotics
  - bin-picking
  - grasp-planning
