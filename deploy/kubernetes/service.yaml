# Regular ClusterIP Service: one virtual IP in front of the replicas, balanced per TCP
# connection by kube-proxy. A gRPC client keeps its connection, so each client sticks to one
# replica; fine for many small clients, or as the backend of an L7 gRPC balancer (Envoy,
# ingress-nginx with `nginx.ingress.kubernetes.io/backend-protocol: "GRPC"`), which balances
# per request (docs/deploy.md). Clients that balance themselves use service-headless.yaml.
apiVersion: v1
kind: Service
metadata:
  name: taco-server
  labels:
    app.kubernetes.io/name: taco-server
    app.kubernetes.io/part-of: taco
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: taco-server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
    - name: metrics
      port: 9464
      targetPort: metrics
      protocol: TCP
      appProtocol: http
