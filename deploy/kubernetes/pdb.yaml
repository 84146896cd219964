# Voluntary disruptions (node drains, cluster upgrades) take at most one replica at a time; the
# others keep answering and the clients fail over to them.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: taco-server
  labels:
    app.kubernetes.io/name: taco-server
    app.kubernetes.io/part-of: taco
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: taco-server
