# Everything of kustomization.yaml goes into this namespace (its `namespace:` field).
apiVersion: v1
kind: Namespace
metadata:
  name: taco
  labels:
    app.kubernetes.io/part-of: taco
    # The pods meet the "restricted" Pod Security Standard (non-root, no privilege
    # escalation, all capabilities dropped, RuntimeDefault seccomp).
    pod-security.kubernetes.io/enforce: restricted
