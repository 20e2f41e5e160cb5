// Package ofzones is a CoreDNS plugin that serves every OpenFLAME zone file of one directory
// from a compact in-memory index. See README.md for the syntax, what it serves and how it
// differs from other authoritative servers (docs/dns.md has the table of intended differences).
package ofzones

import (
	"sync"
	"sync/atomic"
	"time"

	"github.com/coredns/caddy"
	"github.com/coredns/coredns/core/dnsserver"
	"github.com/coredns/coredns/plugin"
	clog "github.com/coredns/coredns/plugin/pkg/log"
	"github.com/coredns/coredns/plugin/transfer"
	"github.com/miekg/dns"
)

const pluginName = "ofzones"

var oflog = clog.NewWithPlugin(pluginName)

func init() { plugin.Register(pluginName, setup) }

// OfZones is the plugin: the zones of one directory, swapped atomically on reload.
type OfZones struct {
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

// New returns the plugin for the zone files of dir under the given zones, not yet loaded.
func New(dir string, within []string, interval time.Duration) *OfZones {
	z := &OfZones{dir: dir, interval: interval, stop: make(chan struct{}), failed: map[string]fileStamp{}, loading: map[string]bool{}}
	for _, w := range within {
		z.within = append(z.within, dns.CanonicalName(w))
	}
	empty := map[string]*ofzone{}
	z.zones.Store(&empty)
	return z
}

// parse reads the directive:
//
//	ofzones DIR {
//	    reload 1s
//	}
func parse(c *caddy.Controller) (dir string, interval time.Duration, err error) {
	interval = time.Second
	for c.Next() {
		args := c.RemainingArgs()
		if len(args) != 1 {
			return "", 0, c.ArgErr()
		}
		dir = args[0]
		for c.NextBlock() {
			switch c.Val() {
			case "reload":
				a := c.RemainingArgs()
				if len(a) != 1 {
					return "", 0, c.ArgErr()
				}
				d, err := time.ParseDuration(a[0])
				if err != nil {
					return "", 0, err
				}
				if d < 0 {
					return "", 0, c.Errf("reload %s is negative", a[0])
				}
				interval = d
			default:
				return "", 0, c.Errf("unknown property %q", c.Val())
			}
		}
	}
	if dir == "" {
		return "", 0, c.ArgErr()
	}
	return dir, interval, nil
}

func setup(c *caddy.Controller) error {
	dir, interval, err := parse(c)
	if err != nil {
		return plugin.Error(pluginName, err)
	}
	cfg := dnsserver.GetConfig(c)
	z := New(dir, []string{cfg.Zone}, interval)
	if _, err := z.scan(true); err != nil {
		return plugin.Error(pluginName, err)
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

// Name implements plugin.Handler.
func (z *OfZones) Name() string { return pluginName }

// Ready is true once the zone directory has been read (the ready plugin asks).
func (z *OfZones) Ready() bool { return z.loaded.Load() }
