# Scales the replicas on CPU. The search is FLOP-bound (server/taco-server/README.md,
# "Benchmarks"): a 2-core replica at the default budget saturates at about 60 answers/s
# (30 vehicles at 2 Hz), and past that it sheds requests (RESOURCE_EXHAUSTED) rather than
# queueing them, so CPU utilisation is the load signal. 70 % of the 2-core request leaves room
# for a burst while a new replica starts (its startup probe passes once the model is loaded).
# Needs the metrics server (metrics.k8s.io) in the cluster.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: taco-server
  labels:
    app.kubernetes.io/name: taco-server
    app.kubernetes.io/part-of: taco
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: taco-server
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 30
    scaleDown:
      # Vehicles fly in sessions: keep the replicas for 5 minutes after the load drops.
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
