// ofzones: serves every OpenFLAME zone file of one directory from a compact in-memory index.
//
// The file plugin keeps each zone in a tree of names compared label by label, and looks up a
// name by searching that tree once per label below the zone's origin: a cell's PTR is eight
// labels below its shard, so most of a query's time went into name comparisons (pprof:
// tree.less and tree.prevDot, 40 % of CoreDNS's CPU at 10k services), and each record is a
// Go struct of its own (4.5x the zone file's bytes in live heap). This plugin keeps, per zone,
// the owner names in canonical order, a hash map from name to position, and every owner's
// records packed in wire form (type, TTL, rdata) in one byte slice; a query is one map lookup,
// its records are unpacked when answered. It serves the records the publisher writes (see
// docs/dns.md): positive answers with their RRSIGs, NODATA and NXDOMAIN with the SOA and the
// NSEC records that prove them (the owner's NSEC, or the covering NSEC and the one covering the
// wildcard at the closest encloser), empty non-terminals, referrals at zone cuts (NS, DS or the
// NSEC proving there is none, glue), DS queries for a child zone from its parent, zone transfers
// (the transfer plugin) and NOTIFY when a zone's serial changes. It does not serve wildcards,
// CNAME or DNAME (the publisher writes none).
//
//	ofzones DIR {
//	    reload 1s     # how often each db.* file's mtime and size are checked (0: never)
//	}
//
// Files are db.<origin> whose first line is the publisher's marker; a zone under the server
// block's zones is served. A file that fails to parse keeps the zone's previous version.
package main

import (
	"bytes"
	"context"
	"encoding/binary"
	"errors"
	"fmt"
	"os"
	"path/filepath"
	"runtime"
	"sort"
	"strings"
	"sync"
	"sync/atomic"
	"time"

	"github.com/coredns/caddy"
	"github.com/coredns/coredns/core/dnsserver"
	"github.com/coredns/coredns/plugin"
	clog "github.com/coredns/coredns/plugin/pkg/log"
	"github.com/coredns/coredns/plugin/transfer"
	"github.com/coredns/coredns/request"
	"github.com/miekg/dns"
)

const ofzonesMarker = "; openflame-dns zone "

var oflog = clog.NewWithPlugin("ofzones")

func init() { plugin.Register("ofzones", setupOfZones) }

// ofzone is one zone, immutable once built.
type ofzone struct {
	origin string
	names  []string          // owner names, lowercase FQDN, canonical order (names[0] == origin)
	index  map[string]uint32 // name -> position in names
	offs   []uint32          // records of names[i] are data[offs[i]:offs[i+1]]
	data   []byte            // per record: type (2), TTL (4), rdata length (2), rdata
	cuts   map[string]bool   // names other than the origin that hold NS: delegations
	serial uint32
	soa    []wrr     // the SOA and its RRSIGs, ready for negative answers
	soaRR  *dns.SOA  // the SOA, for zone transfers
	stamp  fileStamp // the file's mtime and size when it was read
}

type ofZones struct {
	Next     plugin.Handler
	dir      string
	within   []string // the server block's zones
	interval time.Duration
	zones    atomic.Pointer[map[string]*ofzone]
	xfer     *transfer.Transfer
	loaded   atomic.Bool
	stop     chan struct{}
	once     sync.Once
	mu       sync.Mutex           // serializes changes of zones, failed and loading
	failed   map[string]fileStamp // files that did not parse, not read again until they change
	loading  map[string]bool      // big zones being loaded in the background
	logged   bool                 // the log plugin is in the chain: answers go through WriteMsg
}

func setupOfZones(c *caddy.Controller) error {
	z := &ofZones{interval: time.Second, stop: make(chan struct{}), failed: map[string]fileStamp{}, loading: map[string]bool{}}
	for c.Next() {
		args := c.RemainingArgs()
		if len(args) != 1 {
			return plugin.Error("ofzones", c.ArgErr())
		}
		z.dir = args[0]
		for c.NextBlock() {
			switch c.Val() {
			case "reload":
				a := c.RemainingArgs()
				if len(a) != 1 {
					return plugin.Error("ofzones", c.ArgErr())
				}
				d, err := time.ParseDuration(a[0])
				if err != nil {
					return plugin.Error("ofzones", err)
				}
				z.interval = d
			default:
				return plugin.Error("ofzones", c.Errf("unknown property %q", c.Val()))
			}
		}
	}
	cfg := dnsserver.GetConfig(c)
	z.within = []string{dns.CanonicalName(cfg.Zone)}
	empty := map[string]*ofzone{}
	z.zones.Store(&empty)
	if _, err := z.scan(true); err != nil {
		return plugin.Error("ofzones", err)
	}
	z.loaded.Store(true)
	c.OnStartup(func() error {
		if t, ok := cfg.Handler("transfer").(*transfer.Transfer); ok {
			z.xfer = t
		}
		z.logged = cfg.Handler("log") != nil
		if z.interval > 0 {
			go z.reloadLoop()
		}
		return nil
	})
	c.OnShutdown(func() error {
		z.once.Do(func() { close(z.stop) })
		return nil
	})
	cfg.AddPlugin(func(next plugin.Handler) plugin.Handler {
		z.Next = next
		return z
	})
	return nil
}

func (z *ofZones) Name() string { return "ofzones" }

// Ready is true once the zone directory has been read (the ready plugin asks).
func (z *ofZones) Ready() bool { return z.loaded.Load() }

func (z *ofZones) reloadLoop() {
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
func (z *ofZones) scan(initial bool) ([]string, error) {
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
func (z *ofZones) load(j zoneJob) bool {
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
func (z *ofZones) loadAll(jobs []zoneJob) error {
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

func (z *ofZones) notify(origins []string) {
	if z.xfer == nil {
		return
	}
	for _, origin := range origins {
		if err := z.xfer.Notify(origin); err != nil {
			oflog.Warningf("notify for %s: %s", origin, err)
		}
	}
}

func (z *ofZones) serves(origin string) bool {
	for _, w := range z.within {
		if dns.IsSubDomain(w, origin) {
			return true
		}
	}
	return false
}

var errNoMarker = errors.New("not an openflame zone file")

func loadOfZone(path, origin string, stamp fileStamp) (*ofzone, error) {
	raw, err := os.ReadFile(path)
	if err != nil {
		return nil, err
	}
	if !bytes.HasPrefix(raw, []byte(ofzonesMarker)) {
		return nil, errNoMarker
	}
	zp := dns.NewZoneParser(bytes.NewReader(raw), origin, path)
	zp.SetIncludeAllowed(false)
	owners := map[string][]dns.RR{}
	for rr, ok := zp.Next(); ok; rr, ok = zp.Next() {
		name := dns.CanonicalName(rr.Header().Name)
		if !dns.IsSubDomain(origin, name) {
			return nil, fmt.Errorf("%s is outside the zone", name)
		}
		rr.Header().Name = name
		owners[name] = append(owners[name], rr)
	}
	if err := zp.Err(); err != nil {
		return nil, err
	}
	if _, ok := owners[origin]; !ok {
		return nil, errors.New("no records at the origin")
	}
	oz := &ofzone{origin: origin, index: make(map[string]uint32, len(owners)), cuts: map[string]bool{}, stamp: stamp}
	oz.names = make([]string, 0, len(owners))
	for n := range owners {
		oz.names = append(oz.names, n)
	}
	sort.Slice(oz.names, func(i, j int) bool { return canonicalCompare(oz.names[i], oz.names[j]) < 0 })
	oz.offs = make([]uint32, 0, len(oz.names)+1)
	buf := make([]byte, 65535)
	for i, n := range oz.names {
		oz.index[n] = uint32(i)
		oz.offs = append(oz.offs, uint32(len(oz.data)))
		for _, rr := range owners[n] {
			end, err := dns.PackRR(rr, buf, 0, nil, false)
			if err != nil {
				return nil, fmt.Errorf("%s: %w", rr.String(), err)
			}
			hl, _ := dns.PackDomainName(n, buf[end:], 0, nil, false) // the owner's wire length
			rd := buf[hl+10 : end]
			var h [8]byte
			binary.BigEndian.PutUint16(h[0:], rr.Header().Rrtype)
			binary.BigEndian.PutUint32(h[2:], rr.Header().Ttl)
			binary.BigEndian.PutUint16(h[6:], uint16(len(rd)))
			oz.data = append(oz.data, h[:]...)
			oz.data = append(oz.data, rd...)
			switch x := rr.(type) {
			case *dns.SOA:
				if n == origin {
					oz.serial = x.Serial
					oz.soaRR = x
				}
			case *dns.NS:
				if n != origin {
					oz.cuts[n] = true
				}
			}
		}
	}
	oz.offs = append(oz.offs, uint32(len(oz.data)))
	oz.data = append([]byte(nil), oz.data...) // drop the spare capacity of the appends
	oz.soa = oz.rrset(0, dns.TypeSOA, true)
	if len(oz.soa) == 0 || oz.soaRR == nil {
		return nil, errors.New("no SOA at the origin")
	}
	return oz, nil
}

// canonicalCompare orders two lowercase FQDNs as RFC 4034 §6.1 does: label by label from the
// right, each label as an octet string (a shorter one first when it is a prefix), a name before
// the names below it. It allocates nothing (it runs about 20 times per NXDOMAIN).
func canonicalCompare(a, b string) int {
	ai, bi := len(a)-1, len(b)-1 // the dot ending the label to read next
	for {
		if ai <= 0 || bi <= 0 {
			switch {
			case ai <= 0 && bi <= 0:
				return 0
			case ai <= 0:
				return -1
			default:
				return 1
			}
		}
		as := strings.LastIndexByte(a[:ai], '.') + 1
		bs := strings.LastIndexByte(b[:bi], '.') + 1
		if c := strings.Compare(a[as:ai], b[bs:bi]); c != 0 {
			return c
		}
		ai, bi = as-1, bs-1
	}
}

// wrr is one record as stored: its owner and type (2), TTL (4), rdata length (2), rdata.
type wrr struct {
	owner string
	rec   []byte
}

// rrset returns the records of type t at names[i], followed, when do, by the RRSIGs covering t.
func (oz *ofzone) rrset(i uint32, t uint16, do bool) []wrr {
	var out, sigs []wrr
	owner := oz.names[i]
	for off, end := int(oz.offs[i]), int(oz.offs[i+1]); off < end; {
		typ := binary.BigEndian.Uint16(oz.data[off:])
		rdlen := int(binary.BigEndian.Uint16(oz.data[off+6:]))
		rd := off + 8
		rec := oz.data[off : rd+rdlen]
		off = rd + rdlen
		switch {
		case typ == t:
			out = append(out, wrr{owner, rec})
		case do && typ == dns.TypeRRSIG && rdlen >= 2 && binary.BigEndian.Uint16(rec[8:]) == t:
			sigs = append(sigs, wrr{owner, rec})
		}
	}
	return append(out, sigs...)
}

// successor is the position of the first name after qname in canonical order (len(names) if none).
func (oz *ofzone) successor(qname string) int {
	return sort.Search(len(oz.names), func(i int) bool { return canonicalCompare(oz.names[i], qname) > 0 })
}

// exists: qname owns records or is an empty non-terminal (a name below it owns records).
func (oz *ofzone) exists(qname string) bool {
	if _, ok := oz.index[qname]; ok {
		return true
	}
	s := oz.successor(qname)
	return s < len(oz.names) && dns.IsSubDomain(qname, oz.names[s])
}

func (oz *ofzone) nsecCovering(qname string, do bool) ([]wrr, string) {
	p := oz.successor(qname) - 1
	if p < 0 || !do {
		return nil, ""
	}
	return oz.rrset(uint32(p), dns.TypeNSEC, true), oz.names[p]
}

// glue: A and AAAA records of the NS targets at or under “under“ that this zone holds (for a
// referral, the cut: as the file plugin, no sibling glue).
func (oz *ofzone) glue(ns []wrr, under string, do bool) []wrr {
	var out []wrr
	for _, rr := range ns {
		if binary.BigEndian.Uint16(rr.rec) != dns.TypeNS {
			continue
		}
		target, _, err := dns.UnpackDomainName(rr.rec, 8)
		if err != nil {
			continue
		}
		t := dns.CanonicalName(target)
		if !dns.IsSubDomain(under, t) {
			continue
		}
		if i, ok := oz.index[t]; ok {
			out = append(out, oz.rrset(i, dns.TypeA, do)...)
			out = append(out, oz.rrset(i, dns.TypeAAAA, do)...)
		}
	}
	return out
}

// zoneFor finds the zone to answer qname from: the longest origin that qname is at or under; for
// DS at a child zone's origin, the parent's zone, which holds the DS.
func zoneFor(zones map[string]*ofzone, qname string, qtype uint16) *ofzone {
	name := qname
	for {
		if oz, ok := zones[name]; ok {
			if qtype == dns.TypeDS && name == qname {
				if i, end := dns.NextLabel(name, 0); !end {
					if parent := zoneFor(zones, name[i:], 0); parent != nil {
						return parent
					}
				}
			}
			return oz
		}
		i, end := dns.NextLabel(name, 0)
		if end {
			return nil
		}
		name = name[i:]
	}
}

func (z *ofZones) ServeDNS(ctx context.Context, w dns.ResponseWriter, r *dns.Msg) (int, error) {
	state := request.Request{W: w, Req: r}
	qname := dns.CanonicalName(state.Name())
	qtype := state.QType()
	oz := zoneFor(*z.zones.Load(), qname, qtype)
	if oz == nil {
		if z.Next == nil {
			return dns.RcodeRefused, nil // under the block's zone, but no zone file for it
		}
		return plugin.NextOrFailure(z.Name(), z.Next, ctx, w, r)
	}
	if r.Opcode != dns.OpcodeQuery || len(r.Question) != 1 {
		return dns.RcodeNotImplemented, nil
	}
	if qtype == dns.TypeAXFR || qtype == dns.TypeIXFR {
		return dns.RcodeRefused, nil // the transfer plugin, when configured, answered before us
	}
	rep := reply{aa: true}
	oz.answer(&rep, qname, qtype, state.Do())
	buf := packReply(r, qname, &rep, state.Proto() == "tcp")
	if z.logged { // the log plugin learns the rcode and flags only from WriteMsg
		m := new(dns.Msg)
		if err := m.Unpack(buf); err == nil {
			w.WriteMsg(m)
			return dns.RcodeSuccess, nil
		}
	}
	w.Write(buf)
	return dns.RcodeSuccess, nil
}

// reply is an answer being built: records are referred to where the zone stores them.
type reply struct {
	aa                bool
	rcode             int
	answer, ns, extra []wrr
}

// ednsSize is the UDP payload size advertised in answers (DNS flag day 2020).
const ednsSize = 1232

// packReply writes the answer's wire form directly from the stored records: the question as
// asked, each record's owner as a pointer to it when they are the same name (a positive answer),
// rdata uncompressed, an OPT record when the query had one. Over UDP an answer larger than the
// client's size (512 without EDNS) is sent empty with TC set, and the client asks again over TCP.
func packReply(r *dns.Msg, qname string, rep *reply, tcp bool) []byte {
	opt := r.IsEdns0()
	limit := dns.MaxMsgSize
	if !tcp {
		limit = dns.MinMsgSize
		if opt != nil && int(opt.UDPSize()) > limit {
			limit = int(opt.UDPSize())
		}
	}
	buf := make([]byte, 12, 512)
	q := r.Question[0]
	buf = appendName(buf, q.Name)
	buf = binary.BigEndian.AppendUint16(buf, q.Qtype)
	buf = binary.BigEndian.AppendUint16(buf, q.Qclass)
	qend := len(buf)
	for _, sec := range [][]wrr{rep.answer, rep.ns, rep.extra} {
		for _, x := range sec {
			if x.owner == qname {
				buf = append(buf, 0xC0, 12)
			} else {
				buf = appendName(buf, x.owner)
			}
			buf = append(buf, x.rec[0], x.rec[1], 0, byte(dns.ClassINET))
			buf = append(buf, x.rec[2:]...)
		}
	}
	counts := [3]int{len(rep.answer), len(rep.ns), len(rep.extra)}
	tc := false
	if len(buf)+11 > limit {
		buf, counts, tc = buf[:qend], [3]int{}, true
	}
	arcount := counts[2]
	if opt != nil {
		var ttl uint32
		if opt.Do() {
			ttl = 1 << 15
		}
		buf = append(buf, 0)
		buf = binary.BigEndian.AppendUint16(buf, dns.TypeOPT)
		buf = binary.BigEndian.AppendUint16(buf, ednsSize)
		buf = binary.BigEndian.AppendUint32(buf, ttl)
		buf = binary.BigEndian.AppendUint16(buf, 0)
		arcount++
	}
	flags := uint16(1<<15) | uint16(r.Opcode&0xF)<<11 | uint16(rep.rcode&0xF)
	if rep.aa {
		flags |= 1 << 10
	}
	if tc {
		flags |= 1 << 9
	}
	if r.RecursionDesired {
		flags |= 1 << 8
	}
	if r.CheckingDisabled {
		flags |= 1 << 4
	}
	binary.BigEndian.PutUint16(buf[0:], r.Id)
	binary.BigEndian.PutUint16(buf[2:], flags)
	binary.BigEndian.PutUint16(buf[4:], 1)
	binary.BigEndian.PutUint16(buf[6:], uint16(counts[0]))
	binary.BigEndian.PutUint16(buf[8:], uint16(counts[1]))
	binary.BigEndian.PutUint16(buf[10:], uint16(arcount))
	return buf
}

// appendName appends the uncompressed wire form of a presentation name.
func appendName(buf []byte, name string) []byte {
	if strings.IndexByte(name, '\\') >= 0 {
		tmp := make([]byte, 256)
		if n, err := dns.PackDomainName(dns.Fqdn(name), tmp, 0, nil, false); err == nil {
			return append(buf, tmp[:n]...)
		}
	}
	for len(name) > 0 && name != "." {
		i := strings.IndexByte(name, '.')
		if i < 0 {
			i = len(name)
		}
		buf = append(buf, byte(i))
		buf = append(buf, name[:i]...)
		if i == len(name) {
			break
		}
		name = name[i+1:]
	}
	return append(buf, 0)
}

func (oz *ofzone) answer(m *reply, qname string, qtype uint16, do bool) {
	// A zone cut at or above qname (below the origin) makes a referral, except the DS at the cut.
	if len(oz.cuts) > 0 {
		for name := qname; name != oz.origin; {
			if oz.cuts[name] && (name != qname || qtype != dns.TypeDS) {
				i := oz.index[name]
				m.aa = false
				m.ns = oz.rrset(i, dns.TypeNS, false)
				if do {
					if ds := oz.rrset(i, dns.TypeDS, true); len(ds) > 0 {
						m.ns = append(m.ns, ds...)
					} else {
						m.ns = append(m.ns, oz.rrset(i, dns.TypeNSEC, true)...)
					}
				}
				m.extra = oz.glue(m.ns, name, false)
				return
			}
			i, end := dns.NextLabel(name, 0)
			if end {
				break
			}
			name = name[i:]
		}
	}
	if i, ok := oz.index[qname]; ok {
		if rrs := oz.rrset(i, qtype, do); len(rrs) > 0 {
			m.answer = rrs
			if qtype == dns.TypeNS {
				m.extra = oz.glue(rrs, oz.origin, do)
			}
			return
		}
		m.ns = oz.soaFor(do)
		if do {
			m.ns = append(m.ns, oz.rrset(i, dns.TypeNSEC, true)...)
		}
		return
	}
	s := oz.successor(qname)
	ent := s < len(oz.names) && dns.IsSubDomain(qname, oz.names[s])
	m.ns = oz.soaFor(do)
	if !ent {
		m.rcode = dns.RcodeNameError
	}
	if !do {
		return
	}
	deny, denyName := oz.nsecCovering(qname, true)
	m.ns = append(m.ns, deny...)
	if ent {
		return
	}
	// The closest encloser's wildcard does not exist either.
	ce := qname
	for ce != oz.origin {
		i, end := dns.NextLabel(ce, 0)
		if end {
			break
		}
		ce = ce[i:]
		if oz.exists(ce) {
			break
		}
	}
	if wild, wildName := oz.nsecCovering("*."+ce, true); wildName != denyName {
		m.ns = append(m.ns, wild...)
	}
}

func (oz *ofzone) soaFor(do bool) []wrr {
	// A new slice with room for the proofs: answers append to it, and oz.soa is shared.
	n := len(oz.soa)
	if !do {
		n = 1
	}
	return append(make([]wrr, 0, n+4), oz.soa[:n]...)
}

// Transfer implements transfer.Transferer: AXFR of one zone (IXFR answers with the SOA alone when
// the secondary is current, otherwise falls back to AXFR).
func (z *ofZones) Transfer(zone string, serial uint32) (<-chan []dns.RR, error) {
	oz := (*z.zones.Load())[dns.CanonicalName(zone)]
	if oz == nil {
		return nil, transfer.ErrNotAuthoritative
	}
	ch := make(chan []dns.RR)
	go func() {
		defer close(ch)
		soa := oz.soaRR
		if serial != 0 && serial == oz.serial {
			ch <- []dns.RR{soa}
			return
		}
		ch <- []dns.RR{soa}
		for i := range oz.names {
			var rrs []dns.RR
			for _, rr := range oz.all(uint32(i)) {
				if i == 0 && rr.Header().Rrtype == dns.TypeSOA {
					continue
				}
				rrs = append(rrs, rr)
			}
			if len(rrs) > 0 {
				ch <- rrs
			}
		}
		ch <- []dns.RR{soa}
	}()
	return ch, nil
}

func (oz *ofzone) all(i uint32) []dns.RR {
	var out []dns.RR
	owner := oz.names[i]
	for off, end := int(oz.offs[i]), int(oz.offs[i+1]); off < end; {
		typ := binary.BigEndian.Uint16(oz.data[off:])
		ttl := binary.BigEndian.Uint32(oz.data[off+2:])
		rdlen := int(binary.BigEndian.Uint16(oz.data[off+6:]))
		rd := off + 8
		off = rd + rdlen
		h := dns.RR_Header{Name: owner, Rrtype: typ, Class: dns.ClassINET, Ttl: ttl, Rdlength: uint16(rdlen)}
		if rr, _, err := dns.UnpackRRWithHeader(h, oz.data[:rd+rdlen], rd); err == nil {
			out = append(out, rr)
		}
	}
	return out
}
