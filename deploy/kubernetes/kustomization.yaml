# kubectl apply -k deploy/kubernetes      (kubectl >= 1.14; or `kustomize build | kubectl apply -f -`)
# Every other YAML file of this folder is listed here (scripts/validate-deploy checks it).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: taco
resources:
  - namespace.yaml
  - deployment.yaml
  - service-headless.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
  - prometheus-config.yaml
  - datagen-pvc.yaml
  - datagen-job.yaml
# Your registry's images:
# images:
#   - name: taco-server
#     newName: registry.example.com/taco/taco-server
#     newTag: "0.1.0"
#   - name: taco-sim
#     newName: registry.example.com/taco/taco-sim
#     newTag: "0.1.0"
