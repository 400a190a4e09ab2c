# A job small enough to print in seconds: 20 × 20 nodes, 2 layers, DMPC over 2 × 2 regions.
name: standalone
seed: 1
grid: {nx: 20, ny: 20}
part: {shape: square, layers: 2}
controller: {kind: dmpc, regions: [2, 2], horizon: 2}
compare_open_loop: false
