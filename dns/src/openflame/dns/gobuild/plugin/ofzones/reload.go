package ofzones

import (
	"errors"
	"os"
	"path/filepath"
	"runtime"
	"sort"
	"strings"
	"sync"
	"time"

	"github.com/miekg/dns"
)

func (z *OfZones) reloadLoop() {
	t := time.NewTicker(z.interval)
	defer t.Stop()
	for {
		select {
		case <-z.stop:
			return
		case <-t.C:
			changed, err := z.scan(false)
			if err != nil {
				oflog.Errorf("reading %s: %s", z.dir, err)
			}
			z.notify(changed)
		}
	}
}

// scan reads the directory and (re)loads every zone file that is new or whose mtime or size
// changed, and drops zones whose file is gone; it returns the origins whose serial changed. At
// start (initial) every zone is loaded by GOMAXPROCS workers and published at once; on a reload,
// the changed zones are loaded smallest first and each is served as soon as it is loaded, and a
// zone of more than bigZone bytes (the version-1 instance zone) loads in the background, so a
// changed shard is never queued behind it.
func (z *OfZones) scan(initial bool) ([]string, error) {
	paths, err := filepath.Glob(filepath.Join(z.dir, "db.*"))
	if err != nil {
		return nil, err
	}
	old := *z.zones.Load()
	var jobs []zoneJob
	present := map[string]bool{}
	for _, p := range paths {
		base := filepath.Base(p)
		if strings.HasPrefix(base, ".") || strings.HasSuffix(base, ".tmp") {
			continue
		}
		origin := dns.CanonicalName(strings.TrimPrefix(base, "db."))
		if !z.serves(origin) {
			continue
		}
		st, err := os.Stat(p)
		if err != nil {
			continue // renamed away between the glob and the stat
		}
		present[origin] = true
		stamp := fileStamp{st.ModTime(), st.Size()}
		if prev := old[origin]; prev != nil && prev.stamp == stamp {
			continue
		}
		z.mu.Lock()
		skip := z.failed[origin] == stamp || z.loading[origin]
		z.mu.Unlock()
		if !skip {
			jobs = append(jobs, zoneJob{origin, p, stamp})
		}
	}
	z.mu.Lock()
	gone := false
	for o := range old {
		if !present[o] {
			gone = true
		}
	}
	if gone {
		next := make(map[string]*ofzone, len(old))
		for o, oz := range *z.zones.Load() {
			if present[o] {
				next[o] = oz
			}
		}
		z.zones.Store(&next)
	}
	z.mu.Unlock()
	if initial {
		return nil, z.loadAll(jobs)
	}
	sort.Slice(jobs, func(i, j int) bool { return jobs[i].stamp.size < jobs[j].stamp.size })
	var changed []string
	for _, j := range jobs {
		if j.stamp.size > bigZone {
			z.mu.Lock()
			z.loading[j.origin] = true
			z.mu.Unlock()
			go func(j zoneJob) {
				if z.load(j) {
					z.notify([]string{j.origin})
				}
				z.mu.Lock()
				delete(z.loading, j.origin)
				z.mu.Unlock()
			}(j)
			continue
		}
		if z.load(j) {
			changed = append(changed, j.origin)
		}
	}
	return changed, nil
}

const bigZone = 4 << 20

type fileStamp struct {
	mtime time.Time
	size  int64
}

type zoneJob struct {
	origin, path string
	stamp        fileStamp
}

// load parses one zone file and serves it; it returns whether the zone's serial changed. A file
// that fails keeps the zone's previous version and is not read again until it changes.
func (z *OfZones) load(j zoneJob) bool {
	nz, err := loadOfZone(j.path, j.origin, j.stamp)
	z.mu.Lock()
	defer z.mu.Unlock()
	if err != nil {
		z.failed[j.origin] = j.stamp
		if !errors.Is(err, errNoMarker) {
			oflog.Errorf("zone %s: %s (keeping the version loaded before, if any)", j.path, err)
		}
		return false
	}
	delete(z.failed, j.origin)
	cur := *z.zones.Load()
	prev := cur[j.origin]
	next := make(map[string]*ofzone, len(cur)+1)
	for o, oz := range cur {
		next[o] = oz
	}
	next[j.origin] = nz
	z.zones.Store(&next)
	oflog.Infof("Successfully reloaded zone %q in %q with %d SOA serial", j.origin, j.path, nz.serial)
	return prev == nil || prev.serial != nz.serial
}

// loadAll parses the zones of the start with GOMAXPROCS workers and serves them at once.
func (z *OfZones) loadAll(jobs []zoneJob) error {
	loaded := make([]*ofzone, len(jobs))
	var wg sync.WaitGroup
	work := make(chan int)
	for w := 0; w < runtime.GOMAXPROCS(0); w++ {
		wg.Add(1)
		go func() {
			defer wg.Done()
			for i := range work {
				nz, err := loadOfZone(jobs[i].path, jobs[i].origin, jobs[i].stamp)
				if err != nil {
					z.mu.Lock()
					z.failed[jobs[i].origin] = jobs[i].stamp
					z.mu.Unlock()
					if !errors.Is(err, errNoMarker) {
						oflog.Errorf("zone %s: %s", jobs[i].path, err)
					}
					continue
				}
				loaded[i] = nz
			}
		}()
	}
	for i := range jobs {
		work <- i
	}
	close(work)
	wg.Wait()
	z.mu.Lock()
	defer z.mu.Unlock()
	next := map[string]*ofzone{}
	for o, oz := range *z.zones.Load() {
		next[o] = oz
	}
	for _, nz := range loaded {
		if nz != nil {
			next[nz.origin] = nz
		}
	}
	z.zones.Store(&next)
	return nil
}

func (z *OfZones) serves(origin string) bool {
	for _, w := range z.within {
		if dns.IsSubDomain(w, origin) {
			return true
		}
	}
	return false
}
