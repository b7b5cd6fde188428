#!/usr/bin/env python3
"""How well a supervised visible-state encoder reads the state (README, "Where it breaks").

Reads the embedding shards of a `state_targets = "visible"` encoder with `head_output = true` (embeddings of 27
values per camera) straight from a file artifact store's content-addressed directory, and prints, per visible
state dimension, the true standard deviation and the correlation r (and r^2) of the cameras' mean estimate with the
true value. Pure Python (no numpy), reads safetensors by hand; plain (zstd_level = 0) shards only.

usage: embedding_r2.py ARTIFACTS_DIR/cas [SHARDS] [DIM] [ENCODER|-] [KEY=VALUE]   (default 40 shards, sampled with a
fixed seed)

DIM is the embedding size per camera of the encoder to read: 27 (`state_targets = "visible"`, the default), 15
(`"objects"`: the object DoFs alone) or 54 (`"handles"`: the visible state first, then the handles' offsets, which are not scored here). ENCODER keeps only
the shards of the encoder of that name (several encoders of one size can share an artifact store; `-`: any); KEY=VALUE only the shards whose metadata
says so: `layout_seed=1` (an encoder trained on some layouts, `[[compress.encoders]] layouts`, read on another),
`shard=0` (an encoder with `own_shards = 1` read on its own shards, against `shard=1`...). The last lines
are the mean r^2 over the robot's joints, over the object joints that move (sd above 1e-3) and over the TCP.
"""
import os, json, struct, sys, random, math
root=sys.argv[1]
files=[]
for d in os.listdir(root):
    for f in os.listdir(os.path.join(root,d)):
        files.append(os.path.join(root,d,f))
random.seed(1); random.shuffle(files)
VIS=list(range(0,9))+list(range(18,33))+list(range(48,51))
names=[f"q{i}" for i in range(9)]+["knob1","knob2","knob3","knob4","light","slide_door","left_door","right_door","microwave_door","kettle_x","kettle_y","kettle_z","kettle_rx","kettle_ry","kettle_rz"]+["tcp_x","tcp_y","tcp_z"]
# accumulators per dim: n, sx, sy, sxx, syy, sxy (x = estimate cam0 avg cam1, y = true)
used=0
want=int(sys.argv[2]) if len(sys.argv)>2 else 40
DIM=int(sys.argv[3]) if len(sys.argv)>3 else 27
ENC=sys.argv[4] if len(sys.argv)>4 and sys.argv[4]!='-' else None
FILTER=sys.argv[5].split('=',1) if len(sys.argv)>5 else None
if DIM==15:  # `state_targets = "objects"`: the 15 object DoFs alone
    VIS=VIS[9:24]; names=names[9:24]; OFF=9
else:
    OFF=0
K=len(VIS)
acc=[[0.0]*6 for _ in range(K)]
for p in files:
    with open(p,'rb') as fh:
        head=fh.read(8)
        if len(head)<8: continue
        n=struct.unpack('<Q',head)[0]
        if n>10_000_000: continue
        try: h=json.loads(fh.read(n))
        except Exception: continue
        meta=h.get('__metadata__',{})
        if not meta.get('format','').startswith('cacti-embed'): continue
        if ENC is not None and meta.get('encoder')!=ENC: continue
        if FILTER is not None and meta.get(FILTER[0])!=FILTER[1]: continue
        if 'embeddings' not in h or h['embeddings']['shape'][2]!=DIM: continue
        base=8+n
        def read(name):
            t=h[name]; a,b=t['data_offsets']; fh.seek(base+a); raw=fh.read(b-a)
            if t['dtype']=='F16': return struct.unpack(f'<{len(raw)//2}e',raw), t['shape']
            if t['dtype']=='F32': return struct.unpack(f'<{len(raw)//4}f',raw), t['shape']
            raise Exception(t['dtype'])
        e,es=read('embeddings'); s,ss=read('states')
    steps,cams,dim=es; sd=ss[1]
    for t in range(steps):
        st=s[t*sd:(t+1)*sd]
        for j in range(K):
            x=sum(e[(t*cams+c)*dim+j] for c in range(cams))/cams
            y=st[VIS[j]]
            a=acc[j]; a[0]+=1;a[1]+=x;a[2]+=y;a[3]+=x*x;a[4]+=y*y;a[5]+=x*y
    used+=1
    if used>=want: break
print("shards",used)
if used==0: sys.exit("no embedding shards of that size" + (f" from encoder {ENC}" if ENC else ""))
groups={"robot q":[],"object joints (moving)":[],"tcp":[]}
for j in range(K):
    n,sx,sy,sxx,syy,sxy=acc[j]
    vx=sxx/n-(sx/n)**2; vy=syy/n-(sy/n)**2; c=sxy/n-sx*sy/n/n
    r=c/math.sqrt(vx*vy) if vx>1e-12 and vy>1e-12 else float('nan')
    sd=math.sqrt(max(vy,0))
    print(f"{names[j]:15s} sd_true={sd:.4f} r={r:.3f} r2={r*r:.3f}")
    if r==r:
        jj=j+OFF
        if jj<9: groups["robot q"].append(r*r)
        elif jj<24:
            if sd>1e-3: groups["object joints (moving)"].append(r*r)
        else: groups["tcp"].append(r*r)
for g,v in groups.items():
    if v: print(f"mean r2 {g}: {sum(v)/len(v):.3f} over {len(v)}")
