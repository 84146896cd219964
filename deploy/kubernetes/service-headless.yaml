# Headless Service: no virtual IP, the DNS name resolves to every ready replica's pod IP
#   taco-server-headless.<namespace>.svc.cluster.local  ->  A records, one per ready pod
# For client-side balancing: gRPC keeps one HTTP/2 connection open, so a virtual IP
# (service.yaml) would pin each client to the one replica it first reached. Clients that
# resolve this name themselves spread their requests over all replicas and drop those whose
# health check fails (docs/deploy.md, "Many machines"). Pods leave the answer when their
# readiness probe fails (draining after SIGTERM reports NOT_SERVING).
apiVersion: v1
kind: Service
metadata:
  name: taco-server-headless
  labels:
    app.kubernetes.io/name: taco-server
    app.kubernetes.io/part-of: taco
spec:
  clusterIP: None
  # Only ready pods are in DNS (the default, spelled out).
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: taco-server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
